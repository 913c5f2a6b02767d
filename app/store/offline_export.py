"""Labels as offline preference-RL code reads them: Preference Transformer's ``pref_dataset`` in one ``.npz``.

Preference Transformer (Kim et al., ICLR 2023; github.com/csmile-1006/PreferenceTransformer) trains its reward
models (MR, NMR, PrefTransformer) on a dict of arrays built by ``JaxPref/reward_transform.py``
(``load_queries_with_indices``) and batched by ``replay_buffer.index_batch``: ``observations`` /
``observations_2`` (N, T, obs_dim), ``actions`` / ``actions_2`` (N, T, act_dim), ``timestep_1`` /
``timestep_2`` (N, T) int32 counting 1..T, and ``labels`` (N, 2): [1, 0] the first segment preferred,
[0, 1] the second, [0.5, 0.5] equal. ``script_labels`` (N, 2) is its scripted teacher's answer from the true
rewards (``1 * (sum_r_1 < sum_r_2)``, one-hot), written when every pair carries them. ``np.load`` gives that
dict back (no pickle). One row per pair, ordered by pair id: its ``labels`` are the majority of the pair's
counted answers (skips ignored; a tie or a majority of "equal" is [0.5, 0.5]); ``votes`` (N, 3) int32 holds
the left / right / equal counts. Segments are the learner's order (``left`` first).
"""

from __future__ import annotations

import os
import tempfile
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, func, select
from sqlmodel import Session

from app.store.models import Label, Pair
from app.store.payload import decode_payload

FORMATS = ("jsonl", "preference-transformer")
_VOTE = {"left": 0, "right": 1, "equal": 2}


@dataclass(frozen=True)
class ExportFilter:
    """Which labels an offline export counts."""

    run_id: str | None = None
    """Only pairs of this run."""
    source: str = "human"
    """``human`` or ``oracle`` labels."""
    since: datetime | None = None
    """Only labels given at or after this (aware UTC) time."""
    excluded: bool = False
    """Also count the labels of excluded annotators (kept in SQL, never given to a learner)."""
    gold: bool = False
    """Also export gold pairs (copies with a known answer that measure annotators)."""


def _votes(s: Session, f: ExportFilter) -> dict[str, np.ndarray]:
    """Pair id -> [left, right, equal] counts of the labels ``f`` counts."""
    stmt = (
        select(Label.pair_id, Label.choice, func.count())
        .join(Pair, Pair.id == Label.pair_id)
        .where(Label.source == f.source, Label.choice.in_(tuple(_VOTE)))
        .group_by(Label.pair_id, Label.choice)
    )
    if f.run_id:
        stmt = stmt.where(Pair.run_id == f.run_id)
    if f.since is not None:
        stmt = stmt.where(Label.created_at >= f.since)
    if not f.excluded:
        stmt = stmt.where(Label.excluded.is_(False))
    if not f.gold:
        stmt = stmt.where(Pair.gold_answer.is_(None))
    out: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(3, np.int32))
    for pair_id, choice, n in s.exec(stmt).all():
        out[pair_id][_VOTE[choice]] += n
    return dict(out)


def majority(votes: np.ndarray) -> np.ndarray:
    """PT's label of [left, right, equal] counts: one-hot for a strict majority of a side, else [0.5, 0.5]."""
    left, right, equal = (int(v) for v in votes)
    if left > max(right, equal):
        return np.array([1.0, 0.0])
    if right > max(left, equal):
        return np.array([0.0, 1.0])
    return np.array([0.5, 0.5])


def pt_dataset(s: Session, f: ExportFilter) -> dict[str, np.ndarray]:
    """The ``pref_dataset`` dict of the labels ``f`` counts; ``ValueError`` when the pairs cannot share arrays
    (several envs or segment lengths: filter by run) or there are none."""
    votes = _votes(s, f)
    if not votes:
        raise ValueError("no labels match the filters: nothing to export")
    ids = sorted(votes)
    shapes = s.exec(select(Pair.env, Pair.segment_length).where(Pair.id.in_(ids)).distinct()).all()
    if len(shapes) != 1:
        spans = ", ".join(f"{e}/{h}" for e, h in shapes)
        raise ValueError(f"the labeled pairs span {len(shapes)} env/length combinations ({spans}): export one run "
                         "at a time with --run")  # fmt: skip
    n, (_, h) = len(ids), shapes[0]
    out: dict[str, np.ndarray] = {}
    rewards_everywhere = True
    rows = s.exec(select(Pair.id, Pair.payload).where(Pair.id.in_(ids)).order_by(Pair.id).execution_options(
        yield_per=200))  # fmt: skip
    for i, (pair_id, blob) in enumerate(rows):
        arrays = decode_payload(blob)
        if not out:  # sized from the first pair: every pair has the same env, so the same dims
            for key, side in (("observations", "left_obs"), ("observations_2", "right_obs"),
                              ("actions", "left_actions"), ("actions_2", "right_actions")):  # fmt: skip
                out[key] = np.zeros((n, h, arrays[side].shape[1]), np.float32)
            returns = np.zeros((n, 2))
        out["observations"][i], out["observations_2"][i] = arrays["left_obs"], arrays["right_obs"]
        out["actions"][i], out["actions_2"][i] = arrays["left_actions"], arrays["right_actions"]
        r1, r2 = arrays.get("left_true_rewards"), arrays.get("right_true_rewards")
        if r1 is None or r2 is None or r1.size != h or r2.size != h:
            rewards_everywhere = False
        else:
            returns[i] = r1.sum(), r2.sum()
        assert pair_id == ids[i]
    out["timestep_1"] = np.tile(np.arange(1, h + 1, dtype=np.int32), (n, 1))
    out["timestep_2"] = out["timestep_1"].copy()
    out["votes"] = np.stack([votes[p] for p in ids])
    out["labels"] = np.stack([majority(votes[p]) for p in ids])
    if rewards_everywhere:
        out["script_labels"] = np.eye(2)[(returns[:, 0] < returns[:, 1]).astype(int)]
    return out


def write_pt(engine: Engine, out: Path, f: ExportFilter) -> int:
    """Write ``pt_dataset`` to ``out`` (``.npz``) atomically (temp file, fsync, rename); returns the pairs."""
    out = Path(out)
    with Session(engine) as s:
        data = pt_dataset(s, f)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as fh:  # a file object: np.savez would append ".npz" to a name
            np.savez_compressed(fh, **data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return len(data["labels"])
