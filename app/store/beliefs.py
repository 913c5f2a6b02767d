"""The learner's beliefs per pair in SQL: written after each fit, the newest fits kept, read by researchers.

The learner hands its sink a ``learner.metrics.Beliefs`` after each fit (``learner.beliefs``);
``write_beliefs`` stores one ``PairBelief`` row per pair in one short transaction: P[left ≻ right], its
spread, and the per-step reward strips as float16 (``encode_strips``: 4 × H × 2 bytes, 400 bytes a pair
at H = 50). Rows are versioned by the fit that made them; a run keeps its newest ``KEEP_FITS`` fits. A
learner that starts over from an earlier fit (a lost checkpoint) replaces the newer rows it no longer
stands behind.

Only researchers' routes read these rows (``pair_view``, ``app.store.review``); the web never loads torch.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import delete, func, insert, select
from sqlmodel import Session

from app.store.models import Label, Pair, PairBelief
from app.store.payload import decode_payload
from app.store.queries import SWAP_CHOICE

#: Fits kept per run: the newest and the one before (what changed at the last fit).
KEEP_FITS = 2
#: Ids per ``IN (...)`` list: under SQLite's smallest bound-parameter limit (999).
ID_CHUNK = 500
STRIP_ROWS = ("left_mean", "left_std", "right_mean", "right_std")


def encode_strips(reward_mean: np.ndarray, reward_std: np.ndarray) -> bytes:
    """One pair's strips, ``(2, H)`` mean and std (left row first), as float16 ``(4, H)`` bytes."""
    rows = np.stack([reward_mean[0], reward_std[0], reward_mean[1], reward_std[1]])  # (4, H)
    return np.ascontiguousarray(rows, dtype="<f2").tobytes()


def decode_strips(blob: bytes, steps: int) -> dict[str, list[float]]:
    """``encode_strips``' bytes back as ``{"left_mean": [...], "left_std": ..., ...}`` (H floats each)."""
    rows = np.frombuffer(blob, dtype="<f2").reshape(4, steps).astype(np.float64)
    return {name: [round(float(v), 4) for v in row] for name, row in zip(STRIP_ROWS, rows)}


def write_beliefs(s: Session, run_id: str, beliefs: Any, now: datetime) -> int:
    """Store one fit's ``Beliefs`` for the run's pairs among ``beliefs.pair_ids`` (others are skipped), drop
    rows of this fit or later (a learner that started over) and of fits older than ``KEEP_FITS``; returns
    how many rows were written."""
    fit, ids = int(beliefs.fit), list(beliefs.pair_ids)
    known: set[str] = set()
    for i in range(0, len(ids), ID_CHUNK):
        chunk = ids[i : i + ID_CHUNK]
        known.update(s.exec(select(Pair.id).where(Pair.run_id == run_id, Pair.id.in_(chunk))).scalars())
    rows = [
        {"run_id": run_id, "pair_id": pid, "fit": fit, "env_step": int(beliefs.env_step),
         "p_left": float(beliefs.p_left[i]), "p_std": float(beliefs.p_std[i]),
         "steps": int(beliefs.reward_mean.shape[-1]),
         "strips": encode_strips(beliefs.reward_mean[i], beliefs.reward_std[i]), "created_at": now}
        for i, pid in enumerate(ids) if pid in known
    ]  # fmt: skip
    s.exec(delete(PairBelief).where(PairBelief.run_id == run_id, PairBelief.fit >= fit))
    if rows:
        s.execute(insert(PairBelief), rows)  # one executemany
    s.exec(delete(PairBelief).where(PairBelief.run_id == run_id, PairBelief.fit <= fit - KEEP_FITS))
    return len(rows)


def latest_fit(s: Session, run_id: str) -> int | None:
    """The newest fit of the run with beliefs stored, or None."""
    return s.exec(select(func.max(PairBelief.fit)).where(PairBelief.run_id == run_id)).scalar_one()


def belief_of(s: Session, pair_id: str) -> PairBelief | None:
    """The newest belief about a pair (for a gold copy: about the pair it copies)."""
    pair = s.get(Pair, pair_id)
    if pair is None:
        return None
    of = pair.gold_of or pair.id
    q = select(PairBelief).where(PairBelief.pair_id == of).order_by(PairBelief.fit.desc()).limit(1)
    return s.exec(q).scalars().first()


def true_strips(pair: Pair) -> dict[str, list[float]] | None:
    """The simulator's per-step reward of both clips, if the pair stores it (imports may not)."""
    arrays = decode_payload(pair.payload)
    left, right = arrays.get("left_true_rewards"), arrays.get("right_true_rewards")
    if left is None or right is None or left.size != pair.segment_length or right.size != pair.segment_length:
        return None
    return {"left": [round(float(v), 4) for v in left], "right": [round(float(v), 4) for v in right]}


def pair_view(s: Session, pair_id: str, names: dict[int, str]) -> dict | None:
    """Everything the research pair view draws, in the learner's order: clips' file names, the newest
    belief (P, spread, strips; None before the first fit), the true per-step rewards, and every label with
    what its person was shown (``swapped``), what they pressed there and the model's P of the clip they saw
    on the left. ``names``: annotator id -> name. None for an unknown pair."""
    pair = s.get(Pair, pair_id)
    if pair is None:
        return None
    belief = belief_of(s, pair_id)
    p = belief.p_left if belief is not None else None
    labels = []
    for lab in s.exec(select(Label).where(Label.pair_id == pair_id).order_by(Label.id)).scalars():
        swapped = bool(lab.swapped)
        labels.append({
            "label_id": lab.id, "annotator": names.get(lab.annotator_id, "oracle") if lab.annotator_id else "oracle",
            "source": lab.source, "choice": lab.choice, "swapped": swapped,
            "pressed": SWAP_CHOICE[lab.choice] if swapped else lab.choice,
            "p_shown_left": None if p is None else round(1.0 - p if swapped else p, 4),
            "excluded": lab.excluded, "response_ms": lab.response_ms,
        })  # fmt: skip
    gold = s.exec(select(Pair.gold_answer).where(Pair.gold_of == pair.id)).scalars().first()
    return {
        "pair_id": pair.id, "run_id": pair.run_id, "env": pair.env, "segment_length": pair.segment_length,
        "fps": pair.fps, "left_clip": pair.left_clip, "right_clip": pair.right_clip,
        "render_status": pair.render_status, "gold_answer": pair.gold_answer or gold,
        "belief": None if belief is None else {
            "fit": belief.fit, "env_step": belief.env_step, "p_left": round(belief.p_left, 4),
            "p_std": round(belief.p_std, 4), **decode_strips(belief.strips, belief.steps)},
        "true_reward": true_strips(pair), "labels": labels,
    }  # fmt: skip
