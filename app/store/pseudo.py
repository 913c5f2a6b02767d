"""A sample of the pseudo-labels each self-training fit kept, in SQL: rendered like any pair, never served.

The learner hands its sink a ``learner.metrics.PseudoLabels`` after each self-training fit
(``learner.watch``); ``write_pseudo_labels`` stores every sampled pair as a ``Pair`` row with
``meta.teacher = "pseudo"``, ``labels_wanted = 0`` and ``render_status = "pending"``, so the render workers
make its clips (after every pair a person waits for, ``app.render.worker``) while no queue can hand it out:
each serves only pairs with ``labels_count < labels_wanted`` or gold copies, and ``gold.make_gold`` refuses
it. Beside it one ``PseudoSample`` row: the teacher's soft label and confidence, the student's P and strips
(float16, as ``pair_beliefs``), the simulator's answer. A run keeps its newest ``KEEP_SAMPLE_FITS`` fits (older
samples leave with their pairs); a learner that starts over from an earlier fit replaces the newer ones. That is
more than the beliefs keep (``beliefs.KEEP_FITS``, a row per labeled pair a fit): a sample is 20 pairs a fit, and
a researcher browses back through them (``pseudo_fits``) to see how the teacher's pseudo-labels changed.

Only researchers' routes read these (``pseudo_view``, ``pseudo_fits``).
"""

from __future__ import annotations

import hashlib
import math
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import and_, case, delete, func, insert, or_, select
from sqlmodel import Session

from app.store.beliefs import decode_strips, encode_strips, true_strips
from app.store.models import PSEUDO_TEACHER, Pair, PseudoSample, Run
from app.store.payload import encode_payload, pair_arrays

#: ``Pair.meta["teacher"]`` of a pseudo-label's pair (beside "human", "oracle" and "gold").
PSEUDO = PSEUDO_TEACHER
SIDE = {1.0: "left", 0.0: "right"}
#: A run's newest fits whose samples are kept (the page says so); older ones leave with their pairs.
KEEP_SAMPLE_FITS = 5


def pseudo_pair_id(run_id: str, fit: int, i: int, arrays: dict[str, np.ndarray]) -> str:
    """An id of its own (never a query's content id, so a later query of the same segments is a new pair)."""
    h = hashlib.sha256(f"pseudo:{run_id}:{fit}:{i}".encode())
    for key in ("left_obs", "left_actions", "right_obs", "right_actions"):
        h.update(np.ascontiguousarray(arrays[key]).tobytes())
    return f"{run_id[:12]}-ps-{h.hexdigest()[:20]}"


def payloads(sample: Any) -> list[bytes]:
    """Each sampled pair's payload (compressed before the transaction, as the human teacher does)."""
    return [encode_payload(pair_arrays(sample.pairs, i)) for i in range(len(sample.p_teacher))]


def _drop(s: Session, run_id: str, *where) -> int:
    """Delete the run's samples matching ``where`` and their pairs; returns how many."""
    pair_ids = list(s.exec(select(PseudoSample.pair_id).where(PseudoSample.run_id == run_id, *where)).scalars())
    if pair_ids:
        s.exec(delete(PseudoSample).where(PseudoSample.run_id == run_id, *where))
        s.exec(delete(Pair).where(Pair.id.in_(pair_ids), Pair.labels_wanted == 0))  # never a pair people label
    return len(pair_ids)


def write_pseudo_labels(s: Session, run_id: str, sample: Any, blobs: list[bytes], now: datetime) -> int:
    """Store one fit's ``PseudoLabels`` (``blobs``: ``payloads(sample)``), dropping the run's samples of this fit
    or later and of fits older than ``KEEP_SAMPLE_FITS``; returns how many were written (0 for an unknown run)."""
    run = s.get(Run, run_id)
    if run is None:
        return 0
    fit, pairs = int(sample.fit), sample.pairs
    _drop(s, run_id, PseudoSample.fit >= fit)
    rows = []
    for i, blob in enumerate(blobs):
        pid = pseudo_pair_id(run_id, fit, i, pair_arrays(pairs, i))
        s.add(Pair(id=pid, run_id=run_id, env=run.env, segment_length=int(pairs.left.obs.shape[1]), payload=blob,
                   tags=[PSEUDO], meta={"teacher": PSEUDO, "fit": fit, "left_start": int(pairs.left.starts[i]),
                                        "right_start": int(pairs.right.starts[i])},
                   created_at=now + timedelta(microseconds=i), render_status="pending", labels_wanted=0))  # fmt: skip
        truth = float(sample.truth[i])
        rows.append({
            "run_id": run_id, "pair_id": pid, "fit": fit, "env_step": int(sample.env_step), "round": int(sample.round),
            "p_teacher": float(sample.p_teacher[i]), "confidence": float(sample.confidence[i]),
            "p_student": float(sample.p_student[i]), "p_student_std": float(sample.p_student_std[i]),
            "truth": None if math.isnan(truth) else truth, "kept": int(sample.kept),
            "candidates": int(sample.candidates), "steps": int(sample.reward_mean.shape[-1]),
            "strips": encode_strips(sample.reward_mean[i], sample.reward_std[i]), "created_at": now,
        })  # fmt: skip
    s.flush()  # the pairs before the rows that name them
    if rows:
        s.execute(insert(PseudoSample), rows)
    _drop(s, run_id, PseudoSample.fit <= fit - KEEP_SAMPLE_FITS)
    return len(rows)


def latest_pseudo_fit(s: Session, run_id: str) -> int | None:
    """The newest fit of the run with a pseudo-label sample stored, or None."""
    return s.exec(select(func.max(PseudoSample.fit)).where(PseudoSample.run_id == run_id)).scalar_one()


_TEACHER_WRONG = case((or_(and_(PseudoSample.p_teacher > 0.5, PseudoSample.truth == 0.0),
                           and_(PseudoSample.p_teacher <= 0.5, PseudoSample.truth == 1.0)), 1), else_=0)  # fmt: skip


def pseudo_fits(s: Session, run_id: str) -> list[dict]:
    """The run's fits whose samples are kept, newest first: ``[{"fit", "env_step", "pairs", "disagree"}]``
    (``disagree``: pairs whose teacher the simulator contradicts, as ``pseudo_view`` counts them)."""
    rows = s.exec(select(PseudoSample.fit, func.min(PseudoSample.env_step), func.count(), func.sum(_TEACHER_WRONG))
                  .where(PseudoSample.run_id == run_id).group_by(PseudoSample.fit)
                  .order_by(PseudoSample.fit.desc())).all()  # fmt: skip
    return [{"fit": f, "env_step": step, "pairs": n, "disagree": int(wrong or 0)} for f, step, n, wrong in rows]


def _row(sample: PseudoSample, pair: Pair) -> dict:
    """One pseudo-label as the page draws it; ``belief`` and ``true_reward`` as ``beliefs.pair_view``'s."""
    teacher = "left" if sample.p_teacher > 0.5 else "right"
    truth = SIDE.get(sample.truth, "tie") if sample.truth is not None else "tie"
    return {
        "pair_id": pair.id, "segment_length": pair.segment_length, "fps": pair.fps, "render_status": pair.render_status,
        "left_clip": pair.left_clip, "right_clip": pair.right_clip, "p_teacher": round(sample.p_teacher, 4),
        "confidence": round(sample.confidence, 4), "teacher_choice": teacher, "truth": truth,
        "agrees": None if truth == "tie" else truth == teacher, "p_student": round(sample.p_student, 4),
        "p_student_std": round(sample.p_student_std, 4),
        "student_choice": "left" if sample.p_student > 0.5 else "right",
        "belief": {"fit": sample.fit, "env_step": sample.env_step, "p_left": round(sample.p_student, 4),
                   "p_std": round(sample.p_student_std, 4), **decode_strips(sample.strips, sample.steps)},
        "true_reward": true_strips(pair),
    }  # fmt: skip


def pseudo_view(s: Session, run_id: str, fit: int | None = None) -> dict:
    """The run's pseudo-label sample of ``fit`` (default: the newest): ``{"fit", "env_step", "round", "kept",
    "candidates", "agree", "disagree", "ties", "rendered", "pairs": [...]}``, the teacher's wrong answers first
    (then ties, then agreements; each by confidence, highest first). ``fit`` None and ``pairs`` [] before any."""
    fit = latest_pseudo_fit(s, run_id) if fit is None else fit
    found = s.exec(select(PseudoSample, Pair).join(Pair, Pair.id == PseudoSample.pair_id)
                   .where(PseudoSample.run_id == run_id, PseudoSample.fit == (fit or 0))).all()  # fmt: skip
    wrong_first = {False: 0, None: 1, True: 2}
    rows = sorted((_row(sample, pair) for sample, pair in found),
                  key=lambda r: (wrong_first[r["agrees"]], -r["confidence"], r["pair_id"]))  # fmt: skip
    head = found[0][0] if found else None
    return {
        "fit": fit if found else None, "env_step": head.env_step if head else None,
        "round": head.round if head else None,
        "kept": head.kept if head else 0, "candidates": head.candidates if head else 0,
        "agree": sum(r["agrees"] is True for r in rows), "disagree": sum(r["agrees"] is False for r in rows),
        "ties": sum(r["agrees"] is None for r in rows), "rendered": sum(r["render_status"] == "ready" for r in rows),
        "pairs": rows,
    }  # fmt: skip
