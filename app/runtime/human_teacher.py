"""The learner's teacher when it runs under the app: queries become ``Pair`` rows, answers ``Label`` rows.

``SQLTeacher`` implements ``learner.teachers.QueryTeacher`` (submit / poll / fetch / state_dict) on the
database, so the learner never sees Flask or SQL and never blocks on a person:

- ``submit`` writes one ``Pair`` per query in one short transaction and returns the pair ids.
  Who answers a pair is decided at submit from ``Run.teacher`` (the researcher may switch it while the
  run trains) and written to ``Pair.meta["teacher"]``:

  * ``human``: the pair is ``pending``; a render worker makes its clips; annotators label it.
  * ``oracle``: a ``ScriptedTeacher`` (any B-Pref behaviour) answers at once; its answer is stored as a
    ``Label`` with ``source='oracle'`` and ``oracle_spec``, so ``preflab export`` writes the same JSONL
    as for a human run. The pair is never rendered or shown (``render_status='imported'``,
    ``labels_wanted=0``).
  * ``mixed``: as ``human``, and for a random ``Run.audit_fraction`` of the pairs the oracle's answer is
    stored too, for audit only.

- ``poll`` returns ``(pair_id, y)`` once per pair, when its answer is complete: for a human pair when
  ``labels_wanted`` (k) human labels are in and each is older than the undo window (it can no longer be
  taken back); y is the mean of the k answers' y, NaN if all k skipped. For an oracle pair, its one
  oracle label. **Oracle labels on human pairs (mixed-mode audits) are never fed to the learner**: the
  run asked people, and the audit exists to measure them, not to replace them; feeding both would also
  count one query twice. Likewise human labels on an oracle pair are ignored; an oracle label a researcher
  excluded comes back as a skip (NaN), at once or, if already delivered, after ``withdrawn``. A human pair whose
  clips could not be rendered (``render_status='failed'``) comes back once as a skip (NaN), so the
  learner, which asks again only when nothing is outstanding, is never stuck on it.

- The cursor (``state_dict``) is the highest label id such that every label with a lower or equal id
  has been looked at; a label that is not settled yet stops the cursor there, so a label committed a
  little out of id order is never skipped. Answers of k>1 pairs that are partly in travel with it.
  A learner resumed from a checkpoint restores the cursor and sees every label after it again, exactly
  once.

Pair ids are a hash of the pair's content, so a learner that resumes from a checkpoint and asks the very
same queries again (its RNG was restored) gets the pairs it posted before the crash back instead of
duplicates.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Engine, func, select
from sqlmodel import Session

from app.config import utcnow
from app.runtime.withdrawals import withdrawn_pairs
from app.store.engine import transact
from app.store.models import Label, Pair, Run
from app.store.payload import decode_payload, encode_payload, pair_arrays
from learner.types import CHOICE_TO_Y, PairBatch, SegmentBatch, y_to_choice

SETTLE_MARGIN_S = 1.0  # clock slack on top of the undo window before a human answer is final


def content_id(run_id: str, arrays: dict[str, np.ndarray], salt: int = 0) -> str:
    """A pair id that depends only on the run and the two segments' observations and actions."""
    h = hashlib.sha256(run_id.encode())
    for key in ("left_obs", "left_actions", "right_obs", "right_actions"):
        h.update(np.ascontiguousarray(arrays[key]).tobytes())
    h.update(str(salt).encode())
    return f"{run_id[:12]}-{h.hexdigest()[:20]}"


def mean_y(choices: list[str]) -> float:
    """The answer of k labels: mean of the non-skip answers' y; NaN when all skipped."""
    ys = [CHOICE_TO_Y[c] for c in choices if c != "skip"]
    return float(np.mean(ys)) if ys else math.nan


class SQLTeacher:
    """``QueryTeacher`` backed by the PrefLab database (human, oracle or mixed, per ``Run.teacher``)."""

    def __init__(
        self,
        engine: Engine,
        run_id: str,
        env_name: str,
        segment_length: int,
        labels_wanted: int = 1,
        clock: Callable[[], datetime] = utcnow,
        undo_window_s: float = 20,
        oracle: Any | None = None,
        oracle_spec: str = "oracle",
        mode: str | None = None,
        seed: int = 0,
    ):
        """``oracle``: a ``Teacher`` (``label(pairs) -> y``) for oracle and mixed mode; ``mode`` fixes the
        teacher instead of reading ``Run.teacher`` at each submit."""
        self.engine, self.run_id, self.env_name = engine, run_id, env_name
        self.segment_length, self.labels_wanted = segment_length, labels_wanted
        self.clock, self.undo_window_s = clock, undo_window_s
        self.oracle, self.oracle_spec, self.mode = oracle, oracle_spec, mode
        self.rng = np.random.default_rng(seed)
        self.cursor = 0  # every label id <= cursor has been looked at
        self.partial: dict[str, list[str]] = {}  # pair id -> choices seen so far (k > 1)
        self.given_up: set[str] = set()  # pairs whose render failed, reported as skips
        self.withdrawn_labels: set[int] = set()  # excluded labels already reported by ``withdrawn``
        self.skips_owed: list[str] = []  # withdrawn oracle pairs: the next poll answers each as a skip

    # ----- the learner's side -----

    def set_margin(self, margin: float) -> None:
        """Forward B-Pref's skip/equal threshold scale to the scripted oracle."""
        if self.oracle is not None and hasattr(self.oracle, "set_margin"):
            self.oracle.set_margin(margin)

    def submit(self, pairs: PairBatch) -> list[str]:
        """Write the queries to SQL (one short transaction, no training inside it); one id per pair."""
        n = len(pairs)
        if n == 0:
            return []
        mode = self.mode or self._run_teacher()
        if mode in ("oracle", "mixed") and self.oracle is None:
            raise ValueError(f"run {self.run_id} is in {mode} mode but the teacher has no oracle")
        arrays = [pair_arrays(pairs, i) for i in range(n)]
        answers: list[str | None] = [None] * n
        if mode == "oracle":
            answers = [y_to_choice(float(y)) for y in self.oracle.label(pairs)]
        elif mode == "mixed":
            audit = self.rng.random(n) < self._audit_fraction()
            if audit.any():
                ys = self.oracle.label(pairs.take(np.flatnonzero(audit)))
                for i, y in zip(np.flatnonzero(audit), ys, strict=True):
                    answers[int(i)] = y_to_choice(float(y))
        blobs = [encode_payload(a) for a in arrays]  # compress outside the transaction
        return transact(self.engine, self._insert, pairs, arrays, blobs, answers, mode)

    def poll(self) -> list[tuple[str, float]]:
        """``(pair id, y)`` for every pair whose answer completed since the last poll, each once."""
        settled_before = self.clock() - timedelta(seconds=self.undo_window_s + SETTLE_MARGIN_S)
        with Session(self.engine) as s:
            rows = s.exec(
                select(
                    Label.id,
                    Label.pair_id,
                    Label.source,
                    Label.choice,
                    Label.created_at,
                    Label.excluded,
                    Pair.labels_wanted,
                    Pair.meta,
                )
                .join(Pair, Pair.id == Label.pair_id)
                .where(Pair.run_id == self.run_id, Label.id > self.cursor)
                .order_by(Label.id)
            ).all()
        out = self._unrenderable() + [(pid, mean_y([])) for pid in self.skips_owed]
        self.skips_owed = []
        for label_id, pair_id, source, choice, created_at, excluded, wanted, meta in rows:
            answered_by = (meta or {}).get("teacher", "human")
            if source == "human" and created_at >= settled_before:
                break  # not final yet (it may be undone); look again from here next time
            self.cursor = label_id
            if excluded and source == "oracle" and answered_by == "oracle":
                self.withdrawn_labels.add(label_id)  # a researcher excluded it before it was delivered
                out.append((pair_id, mean_y([])))  # nobody else answers an oracle pair: a skip
                continue
            if excluded or answered_by == "gold":
                continue  # an excluded annotator's answer; gold pairs only measure annotators
            if (source == "oracle") != (answered_by == "oracle"):
                continue  # audit labels on human pairs, or stray human labels on oracle pairs
            got = self.partial.setdefault(pair_id, [])
            got.append(choice)
            if len(got) >= max(1, wanted if answered_by != "oracle" else 1):
                del self.partial[pair_id]
                out.append((pair_id, mean_y(got)))
        return out

    def withdrawn(self) -> list[str]:
        """Pairs whose delivered answer included a since-excluded label, each once (``withdrawals``)."""
        return withdrawn_pairs(self)

    def _unrenderable(self) -> list[tuple[str, float]]:
        """Human pairs whose clips could not be made: answered as skips (what k answers there are
        otherwise), so the learner does not wait forever for a pair nobody can be shown."""
        with Session(self.engine) as s:
            failed = s.exec(
                # labels_wanted > 0: a research pair (a pseudo-label's, an oracle pair shown to a researcher)
                # whose clips failed was never asked of anyone
                select(Pair.id, Pair.meta).where(Pair.run_id == self.run_id, Pair.render_status == "failed",
                                                 Pair.labels_wanted > 0)  # fmt: skip
            ).all()
        out = []
        for pid, meta in failed:
            if pid in self.given_up or (meta or {}).get("teacher", "human") == "oracle":
                continue
            self.given_up.add(pid)
            out.append((pid, mean_y(self.partial.pop(pid, []))))
        return out

    def fetch(self, query_ids: list[str]) -> PairBatch:
        """The arrays of pairs ``query_ids`` (e.g. posted just before a crash, not in the checkpoint)."""
        with Session(self.engine) as s:
            rows = {p.id: p for p in s.exec(select(Pair).where(Pair.id.in_(query_ids))).scalars()}
        missing = [q for q in query_ids if q not in rows]
        if missing:
            raise KeyError(f"unknown pairs: {', '.join(missing)}")
        sides: dict[str, dict[str, list]] = {
            side: {k: [] for k in SegmentBatch._fields} for side in ("left", "right")
        }
        for q in query_ids:
            arrays, meta = decode_payload(rows[q].payload), rows[q].meta or {}
            for side in ("left", "right"):
                d = sides[side]
                d["obs"].append(arrays[f"{side}_obs"])
                d["actions"].append(arrays[f"{side}_actions"])
                d["true_rewards"].append(arrays[f"{side}_true_rewards"])
                d["starts"].append(int(meta.get(f"{side}_start", -1)))
                d["states"].append(arrays[f"{side}_states"])

        def seg(d: dict[str, list]) -> SegmentBatch:
            return SegmentBatch(
                obs=np.stack(d["obs"]).astype(np.float32),
                actions=np.stack(d["actions"]).astype(np.float32),
                true_rewards=np.stack(d["true_rewards"]).astype(np.float32),
                starts=np.asarray(d["starts"], np.int64),
                states=np.stack(d["states"]),
            )

        return PairBatch(seg(sides["left"]), seg(sides["right"]))

    def state_dict(self) -> dict:
        """JSON-able: the label cursor, the partial answers of k>1 pairs, what was withdrawn and the skips owed
        for it, the audit and oracle RNGs."""
        orng = getattr(self.oracle, "rng", None)
        return {
            "cursor": self.cursor,
            "partial": {k: list(v) for k, v in self.partial.items()},
            "given_up": sorted(self.given_up),
            "withdrawn_labels": sorted(self.withdrawn_labels),
            "skips_owed": list(self.skips_owed),
            "rng": self.rng.bit_generator.state,
            "oracle_rng": orng.bit_generator.state if orng is not None else None,
            "oracle_margin": getattr(self.oracle, "margin", None),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore what ``state_dict`` returned."""
        self.cursor = int(d.get("cursor", 0))
        self.partial = {k: list(v) for k, v in d.get("partial", {}).items()}
        self.given_up = set(d.get("given_up", []))
        self.withdrawn_labels = {int(x) for x in d.get("withdrawn_labels", [])}
        self.skips_owed = list(d.get("skips_owed", []))
        if d.get("rng") is not None:
            self.rng.bit_generator.state = d["rng"]
        orng = getattr(self.oracle, "rng", None)
        if orng is not None and d.get("oracle_rng") is not None:
            orng.bit_generator.state = d["oracle_rng"]
        if self.oracle is not None and d.get("oracle_margin") is not None:
            self.oracle.margin = d["oracle_margin"]

    def unanswered(self) -> int | None:
        """Pairs of this run still waiting for people (``LoopConfig.ask_early``); None in oracle mode,
        where every query is answered at submit."""
        if (self.mode or self._run_teacher()) == "oracle":
            return None
        return self.outstanding()

    def outstanding(self) -> int:
        """Pairs of this run posted for people that do not have all their labels yet (for the page)."""
        with Session(self.engine) as s:
            return s.exec(
                select(func.count())
                .select_from(Pair)
                .where(
                    Pair.run_id == self.run_id,
                    Pair.labels_count < Pair.labels_wanted,
                    Pair.render_status != "failed",
                )
            ).scalar_one()

    # ----- SQL -----

    def _run_teacher(self) -> str:
        with Session(self.engine) as s:
            run = s.get(Run, self.run_id)
            return run.teacher if run is not None else "human"

    def _audit_fraction(self) -> float:
        with Session(self.engine) as s:
            run = s.get(Run, self.run_id)
            return float(run.audit_fraction) if run is not None else 0.0

    def _insert(
        self,
        s: Session,
        pairs: PairBatch,
        arrays: list[dict],
        blobs: list[bytes],
        answers: list[str | None],
        mode: str,
    ) -> list[str]:
        now = self.clock()
        ids: list[str] = []
        for i, (arr, blob, answer) in enumerate(zip(arrays, blobs, answers, strict=True)):
            pid = self._fresh_id(s, arr, taken=ids)
            ids.append(pid)
            if s.get(Pair, pid) is not None:
                continue  # posted before a crash and not answered yet: the same query again
            oracle_pair = mode == "oracle"
            s.add(
                Pair(
                    id=pid,
                    run_id=self.run_id,
                    env=self.env_name,
                    segment_length=self.segment_length,
                    payload=blob,
                    tags=[],
                    meta={
                        "teacher": "oracle" if oracle_pair else "human",
                        "left_start": int(pairs.left.starts[i]),
                        "right_start": int(pairs.right.starts[i]),
                        # true returns of what people see: automatic gold pairs are picked on them
                        "return_left": float(arr["left_true_rewards"].sum()),
                        "return_right": float(arr["right_true_rewards"].sum()),
                    },
                    created_at=now + timedelta(microseconds=i),
                    render_status="imported" if oracle_pair else "pending",
                    labels_wanted=0 if oracle_pair else self.labels_wanted,
                )
            )
            s.flush()
            if answer is not None:
                s.add(
                    Label(
                        pair_id=pid,
                        annotator_id=None,
                        source="oracle",
                        oracle_spec=self.oracle_spec,
                        choice=answer,
                        created_at=now,
                    )
                )
        s.flush()
        return ids

    def _fresh_id(self, s: Session, arr: dict, taken: list[str]) -> str:
        """The content id, or a salted one when that pair was already asked and answered before."""
        for salt in range(100):
            pid = content_id(self.run_id, arr, salt)
            if pid in taken:
                continue
            if s.get(Pair, pid) is None or not self._consumed(s, pid):
                return pid
        raise RuntimeError("could not find a free pair id")  # pragma: no cover - 100 identical pairs

    def _consumed(self, s: Session, pair_id: str) -> bool:
        """True when the pair has labels and the cursor is past all of them (its answer was delivered)."""
        last = s.exec(select(func.max(Label.id)).where(Label.pair_id == pair_id)).scalar_one()
        return last is not None and last <= self.cursor and pair_id not in self.partial


class HumanTeacher(SQLTeacher):
    """The human-mode teacher; with an ``oracle`` its mode follows ``Run.teacher`` (human/oracle/mixed)."""

    def __init__(self, *args: Any, **kwargs: Any):
        """SQLTeacher's arguments; only the default ``mode`` differs."""
        kwargs.setdefault("mode", None if kwargs.get("oracle") is not None else "human")
        super().__init__(*args, **kwargs)


class OracleSQLTeacher(SQLTeacher):
    """A ScriptedTeacher whose pairs and labels are recorded in SQL exactly like a human run's."""

    def __init__(
        self,
        engine: Engine,
        run_id: str,
        env_name: str,
        segment_length: int,
        oracle: Any,
        oracle_spec: str = "oracle",
        clock: Callable[[], datetime] = utcnow,
        **kwargs,
    ):
        super().__init__(
            engine,
            run_id,
            env_name,
            segment_length,
            clock=clock,
            oracle=oracle,
            oracle_spec=oracle_spec,
            mode="oracle",
            **kwargs,
        )
