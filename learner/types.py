"""Plain data types shared by the learner's parts: segment pairs and their labels.

A label is stored as ``y = P[left ≻ right]``: 1.0 left preferred, 0.0 right preferred, 0.5 equal,
NaN skipped (the pair carries no preference and is discarded).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

LEFT, RIGHT, EQUAL, SKIP = 1.0, 0.0, 0.5, math.nan

#: Names used by the HTTP API and the JSONL contract, mapped to ``y``.
CHOICE_TO_Y: dict[str, float] = {"left": LEFT, "right": RIGHT, "equal": EQUAL, "skip": SKIP}


def y_to_choice(y: float) -> str:
    """Map a label value back to its contract name ("left", "right", "equal", "skip")."""
    if math.isnan(y):
        return "skip"
    if y == LEFT:
        return "left"
    if y == RIGHT:
        return "right"
    if y == EQUAL:
        return "equal"
    raise ValueError(f"label {y!r} is not one of 1.0, 0.0, 0.5 or NaN")


class SegmentBatch(NamedTuple):
    """N segments of H steps each, cut from the replay buffer."""

    obs: np.ndarray  # (N, H, obs_dim) float32
    actions: np.ndarray  # (N, H, act_dim) float32
    true_rewards: np.ndarray  # (N, H) float32; scripted teachers read it, humans never see it
    starts: np.ndarray  # (N,) int64 buffer index of each segment's first step
    states: np.ndarray | None = None  # (N, H, state_dim) float64 physics states, for rendering
    successes: np.ndarray | None = None  # (N, H) bool, Meta-World's success flag per step

    def __len__(self) -> int:
        return self.obs.shape[0]

    def take(self, idx: np.ndarray) -> SegmentBatch:
        """Rows ``idx`` of every field."""
        return SegmentBatch(*(None if f is None else f[idx] for f in self))

    def window(self, margin: int) -> SegmentBatch:
        """Steps ``[margin, H - margin)`` of every segment: the part a teacher judges (SURF's centre)."""
        if margin == 0:
            return self
        h = self.obs.shape[1]
        if not 0 <= 2 * margin < h:
            raise ValueError(f"margin {margin} leaves nothing of {h}-step segments")
        cut = slice(margin, h - margin)
        return SegmentBatch(self.obs[:, cut], self.actions[:, cut], self.true_rewards[:, cut], self.starts + margin,
                            None if self.states is None else self.states[:, cut],
                            None if self.successes is None else self.successes[:, cut])  # fmt: skip


class PairBatch(NamedTuple):
    """N pairs (left[i], right[i]) shown to a teacher."""

    left: SegmentBatch
    right: SegmentBatch

    def __len__(self) -> int:
        return len(self.left)

    def take(self, idx: np.ndarray) -> PairBatch:
        """Pairs ``idx``."""
        return PairBatch(self.left.take(idx), self.right.take(idx))

    def window(self, margin: int) -> PairBatch:
        """Both sides cut to steps ``[margin, H - margin)`` (see :meth:`SegmentBatch.window`)."""
        return PairBatch(self.left.window(margin), self.right.window(margin))


def concat_pairs(batches: list[PairBatch]) -> PairBatch:
    """Stack pair batches along N (fields that are None in any batch stay None)."""

    def cat(segs: list[SegmentBatch]) -> SegmentBatch:
        return SegmentBatch(*(
            None if any(s[i] is None for s in segs) else np.concatenate([s[i] for s in segs])
            for i in range(len(SegmentBatch._fields))
        ))

    return PairBatch(cat([b.left for b in batches]), cat([b.right for b in batches]))
