"""JSONL export and import of labeled pairs (``preflab.pair/1``, see DESIGN.md → Contracts).

Export is deterministic (rows ordered by pair id, source, annotator, label id; keys sorted) and a file
export is written to a temporary file then renamed. Every line carries the pair's per-step ``states`` and
``scene`` when it has them (what rendering needs: docs/pair-files.md) and the pair's ``aggregate``
(``app.store.aggregate``). Import checks every line first and writes nothing if any is bad; it is keyed on
``pair_id`` (and the annotator), so importing a file twice adds nothing; it keeps states and scenes.
Import streams: a first pass checks every line and keeps only a digest per pair, a second pass reads the
lines again and writes them in one transaction, so memory stays a small multiple of one line, not of the
file (RELIABILITY 37). Pseudo-labels live in their own table and are never exported.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, select
from sqlmodel import Session

from app.config import iso_z
from app.store.aggregate import aggregate, pair_votes
from app.store.engine import transact
from app.store.models import Annotator, Label, Pair, Run
from app.store.payload import decode_payload, encode_payload
from app.store.validate import SCHEMA, STATE_DIMS, LineError, Record, parse_line

MAX_REPORTED_ERRORS = 50


class ImportFailed(ValueError):
    """The file was refused; ``errors`` are ``(line_no, message)``, nothing was written."""

    def __init__(self, errors: list[tuple[int, str]]):
        self.errors = errors
        shown = "; ".join(f"line {n}: {m}" for n, m in errors[:5])
        more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
        super().__init__(f"{len(errors)} bad line(s): {shown}{more}")


@dataclass(frozen=True)
class ImportResult:
    """How many rows an import added."""

    pairs_added: int
    labels_added: int
    lines: int


# ---- export --------------------------------------------------------------------------------------


def _iso(ts: datetime) -> str:
    return iso_z(ts)


def _segment(arrays: dict[str, np.ndarray], side: str, env: str, scene: dict | None) -> dict:
    seg = {"observations": arrays[f"{side}_obs"].tolist(), "actions": arrays[f"{side}_actions"].tolist()}
    rewards = arrays.get(f"{side}_true_rewards")
    if rewards is not None and rewards.size:
        seg["true_rewards"] = rewards.tolist()
    states = arrays.get(f"{side}_states")
    # What rendering needs (docs/pair-files.md), float64 written exactly; states of another width (none, or
    # a layout no renderer reads) are left out rather than written into a file that import would refuse.
    if states is not None and states.ndim == 2 and states.shape[1] == STATE_DIMS.get(env):
        seg["states"] = states.astype(np.float64).tolist()
        if scene:
            seg["scene"] = scene
    return seg


def export_records(s: Session, run_id: str | None = None, source: str | None = None) -> Iterator[dict]:
    """One contract record per label, in the order the labels were given (time, then insertion): a
    reader replays the session as it happened; an import keeps that order."""
    stmt = (
        select(Pair, Label, Annotator.name)
        .join(Label, Label.pair_id == Pair.id)
        .outerjoin(Annotator, Annotator.id == Label.annotator_id)
        .order_by(Label.created_at, Label.id)
    )
    if run_id:
        stmt = stmt.where(Pair.run_id == run_id)
    if source:
        stmt = stmt.where(Label.source == source)
    votes = pair_votes(s, run_id, source)  # every label of a pair carries the pair's aggregate
    cache: tuple[str, dict] | None = None
    for pair, label, name in s.exec(stmt.execution_options(yield_per=200)):
        if cache is None or cache[0] != pair.id:  # a pair's labels often come in a row (k > 1, oracle audits)
            arrays, scene = decode_payload(pair.payload), pair.scene or {}
            cache = (pair.id, {side: _segment(arrays, side, pair.env, scene.get(side)) for side in ("left", "right")})
        rec = {
            "schema": SCHEMA,
            "pair_id": pair.id,
            "run_id": pair.run_id,
            "env": pair.env,
            "segment_length": pair.segment_length,
            **cache[1],
            "label": label.choice,
            "source": label.source,
            "annotator": name if label.source == "human" else (label.oracle_spec or "oracle"),
            "created_at": _iso(label.created_at),
        }
        if label.response_ms is not None:
            rec["response_ms"] = label.response_ms
        if label.source == "human" and label.swapped is not None:
            rec["swapped"] = bool(label.swapped)  # left/right stay the learner's order either way
        if label.excluded:
            rec["excluded"] = True  # its annotator was excluded: kept, never given to a learner
        if pair.gold_answer is not None:
            rec["gold_answer"] = pair.gold_answer
        rec["tags"] = list(pair.tags or [])  # on every line, [] included: readers need not guess
        rec["aggregate"] = aggregate(votes.get((pair.id, label.source), Counter()))
        if pair.meta:
            rec["meta"] = dict(pair.meta)
        yield rec


def export_lines(s: Session, run_id: str | None = None, source: str | None = None) -> Iterator[str]:
    """The export as ``\\n``-terminated JSON lines (sorted keys, no NaN)."""
    for rec in export_records(s, run_id, source):
        yield json.dumps(rec, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"


def write_export(engine: Engine, out: Path, run_id: str | None = None, source: str | None = None) -> int:
    """Write the export to ``out`` atomically (temp file, fsync, rename); return the line count."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    n = 0
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f, Session(engine) as s:
            for line in export_lines(s, run_id, source):
                f.write(line)
                n += 1
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return n


# ---- import --------------------------------------------------------------------------------------


Lines = Iterable[str | bytes]


def _records(lines: Lines, spaces: dict[str, tuple[int, int]] | None, errors: list[tuple[int, str]]
             ) -> Iterator[Record]:  # fmt: skip
    """The valid lines as records, one at a time; each bad line's error goes into ``errors``."""
    for n, raw in enumerate(lines, start=1):
        try:
            text = raw.decode("utf-8") if isinstance(raw, bytes) else raw
        except UnicodeDecodeError:
            errors.append((n, "not UTF-8"))
            continue
        if not text.strip():
            continue
        try:
            yield parse_line(text, n, spaces)
        except LineError as exc:
            errors.append((n, str(exc)))


def _digest(rec: Record) -> bytes:
    """What must agree between two lines of one pair: run, env, length and both segments' arrays."""
    h = hashlib.sha256(f"{rec.run_id}|{rec.env}|{rec.segment_length}".encode())
    for key in sorted(rec.arrays):
        h.update(key.encode())
        h.update(np.ascontiguousarray(rec.arrays[key]).tobytes())
    h.update(json.dumps(rec.scene, sort_keys=True).encode())
    return h.digest()


def check_all(lines: Lines, spaces: dict[str, tuple[int, int]] | None = None) -> int:
    """Check every line (blank lines are skipped), keeping a digest per pair, not the records; raise
    ``ImportFailed`` listing each bad line; returns how many records there are."""
    errors: list[tuple[int, str]] = []
    first: dict[str, tuple[int, bytes]] = {}
    keys: dict[tuple[str, str, str], str] = {}
    count = 0
    for rec in _records(lines, spaces, errors):
        seen_line, seen_digest = first.setdefault(rec.pair_id, (rec.line_no, digest := _digest(rec)))
        if seen_line != rec.line_no and seen_digest != digest:
            errors.append((rec.line_no, f"pair_id {rec.pair_id} differs from line {seen_line}"))
            continue
        if keys.setdefault((rec.pair_id, rec.source, rec.annotator), rec.label) != rec.label:
            errors.append((rec.line_no, f"a second, different {rec.source} label by {rec.annotator} for {rec.pair_id}"))
            continue
        count += 1
    if errors:
        raise ImportFailed(errors[:MAX_REPORTED_ERRORS])
    return count


def parse_all(lines: Lines, spaces: dict[str, tuple[int, int]] | None = None) -> list[Record]:
    """Every line as a record (for callers that want them all in memory); ``ImportFailed`` as ``check_all``."""
    lines = list(lines)
    check_all(lines, spaces)
    return list(_records(lines, spaces, []))


def _check_against_db(s: Session, records: list[Record]) -> None:
    errors = []
    for rec in records:
        pair = s.get(Pair, rec.pair_id)
        if pair is not None and (pair.run_id, pair.env, pair.segment_length) != (
            rec.run_id,
            rec.env,
            rec.segment_length,
        ):
            errors.append((rec.line_no, f"pair {rec.pair_id} already exists with another run/env/length"))
    if errors:
        raise ImportFailed(errors[:MAX_REPORTED_ERRORS])


def _annotator_id(s: Session, name: str, cache: dict[str, int]) -> int:
    if name not in cache:
        uid = s.exec(select(Annotator.id).where(Annotator.name == name)).scalar_one_or_none()
        if uid is None:  # a name from another installation: an account that cannot log in
            user = Annotator(name=name, role="annotator", password_hash="")
            s.add(user)
            s.flush()
            uid = user.id
        cache[name] = uid
    return cache[name]


def store_records(s: Session, records: Iterable[Record]) -> ImportResult:
    """Insert what is new in ``records`` in the caller's transaction; a pair that exists with another
    run/env/length raises ``ImportFailed`` (the caller's transaction then writes nothing)."""
    pairs = labels = lines = 0
    users: dict[str, int] = {}
    errors: list[tuple[int, str]] = []
    for rec in records:
        lines += 1
        try:
            _check_against_db(s, [rec])
        except ImportFailed as exc:
            errors += exc.errors
        if errors:
            continue  # keep looking for more of them; nothing will be written
        if s.get(Run, rec.run_id) is None:
            s.add(Run(id=rec.run_id, env=rec.env, method="imported", teacher=rec.source, status="finished"))
            s.flush()
        pair = s.get(Pair, rec.pair_id)
        if pair is None:
            h = rec.segment_length
            arrays = {"left_states": np.zeros((h, 0)), "right_states": np.zeros((h, 0)), **rec.arrays}
            pair = Pair(
                id=rec.pair_id,
                run_id=rec.run_id,
                env=rec.env,
                segment_length=h,
                payload=encode_payload(arrays),
                tags=rec.tags,
                meta=rec.meta,
                scene=rec.scene,
                render_status="imported",
                labels_wanted=0,
                labels_count=0,
            )
            s.add(pair)
            s.flush()
            pairs += 1
        if rec.source == "human":
            uid = _annotator_id(s, rec.annotator, users)
            dup = select(Label.id).where(Label.pair_id == rec.pair_id, Label.annotator_id == uid)
        else:
            uid = None
            dup = select(Label.id).where(Label.pair_id == rec.pair_id, Label.annotator_id.is_(None))
        if s.exec(dup).first() is not None:
            continue
        s.add(
            Label(
                pair_id=rec.pair_id,
                annotator_id=uid,
                source=rec.source,
                choice=rec.label,
                oracle_spec=None if uid else rec.annotator,
                created_at=rec.created_at,
                response_ms=rec.response_ms,
                swapped=rec.swapped,
                excluded=rec.excluded,
            )
        )
        if rec.source == "human" and not rec.excluded:
            pair.labels_count += 1
            pair.labels_wanted = max(pair.labels_wanted, pair.labels_count)
            s.add(pair)
        s.flush()
        labels += 1
    if errors:
        raise ImportFailed(errors[:MAX_REPORTED_ERRORS])
    return ImportResult(pairs_added=pairs, labels_added=labels, lines=lines)


def import_jsonl(
    engine: Engine, lines: Callable[[], Lines] | list, spaces: dict[str, tuple[int, int]] | None = None
) -> ImportResult:
    """Validate every line, then add all new pairs and labels in one transaction (or none). ``lines`` is
    read twice: a list, or a function that opens the lines afresh (a file, a request body)."""
    reread = lines if callable(lines) else (lambda: lines)
    check_all(reread(), spaces)
    return transact(engine, lambda s: store_records(s, _records(reread(), spaces, [])))
