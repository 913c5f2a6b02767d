"""Unlabeled pairs inside one fit: per-member minibatches and the account of the pseudo-labels kept.

The account is what a method *did*: which distinct unlabeled pairs got a pseudo-label it trained on
(confidence ≥ τ) and how many of those agree with the oracle. The oracle's answer (``truth``) comes
from the pairs' true rewards over the labeled window; it is read for the report only, never trained on.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from learner.types import PairBatch

#: Confidence histogram edges, max(P, 1-P) in [0.5, 1].
CONFIDENCE_BINS = np.linspace(0.5, 1.0, 11)


def pair_truth(pairs: PairBatch, margin: int = 0) -> np.ndarray:
    """The oracle's ``y`` per pair from true rewards over ``[margin, H - margin)``: 1, 0, or NaN on a tie."""
    w = pairs.window(margin)
    gap = w.left.true_rewards.sum(1, dtype=np.float64) - w.right.true_rewards.sum(1, dtype=np.float64)  # (N,)
    return np.where(gap > 0, 1.0, np.where(gap < 0, 0.0, np.nan)).astype(np.float32)


class UnlabeledSet:
    """Unlabeled pairs ``(Nu, 2, S, D)``: minibatches per member (SURF ``shuffle_dataset``) and the account."""

    def __init__(self, useg: Tensor, truth: np.ndarray | None, ensemble: int, batch: int,
                 rng: np.random.Generator):  # fmt: skip
        self.useg, self.seg_len, self.rng, self.e = useg, useg.shape[2] if useg.dim() > 2 else 0, rng, ensemble
        self.truth = np.full(len(useg), np.nan, np.float32) if truth is None else np.asarray(truth, np.float32)
        self.b = min(batch, len(useg))
        self.perm, self.pos = self._shuffle(), 0
        self.kept = np.zeros(len(useg), bool)  # got a pseudo-label the method trained on, at least once
        self.label = np.full(len(useg), np.nan, np.float32)  # the last such hard label
        self.p = np.full(len(useg), np.nan, np.float32)  # the P[left ≻ right] that last kept it (a watching sink's)

    def __len__(self) -> int:
        return len(self.useg)

    def __bool__(self) -> bool:
        return self.b > 0

    def _shuffle(self) -> np.ndarray:
        return np.stack([self.rng.permutation(len(self.useg)) for _ in range(self.e)])  # (E, Nu)

    def batch(self) -> tuple[np.ndarray, Tensor]:
        """Indices ``(E, U)`` and pairs ``(E, U, 2, S, D)`` of the next minibatch of every member."""
        if self.pos + self.b > len(self.useg):
            self.perm, self.pos = self._shuffle(), 0
        self.pos += self.b
        idx = self.perm[:, self.pos - self.b : self.pos]  # (E, U)
        return idx, self.useg[idx]

    def record(self, idx: np.ndarray, target: Tensor, keep: Tensor, p: Tensor) -> None:
        """Online pseudo-labels of a minibatch: ``target``, 0/1 ``keep`` and the member's ``p`` ``(E, U)`` for
        pairs ``idx``."""
        k = keep.detach().cpu().numpy() > 0
        rows = idx[k]
        self.kept[rows] = True
        self.label[rows] = target.detach().cpu().numpy()[k] > 0.5
        self.p[rows] = p.detach().cpu().numpy()[k]

    def kept_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows kept at least once and the P that last kept each: what a watching sink samples."""
        rows = np.flatnonzero(self.kept)
        return rows.astype(np.int64), self.p[rows].astype(np.float32)

    def assign(self, kept: np.ndarray, p: np.ndarray) -> None:
        """A teacher's round: pairs ``kept`` (indices) labeled ``p`` (their P[left ≻ right])."""
        self.kept[:] = False
        self.kept[kept] = True
        self.label[:] = np.nan
        self.label[kept] = p > 0.5
        self.p[:] = np.nan
        self.p[kept] = p

    def report(self, conf: np.ndarray, counted: bool = True) -> dict[str, Any]:
        """``pseudo_labels`` (distinct pairs kept), their ``pseudo_label_accuracy`` against the oracle
        (ties left out; NaN when none is kept or the truth is unknown), and the histogram of ``conf``
        (one max(P, 1-P) per unlabeled pair)."""
        hist, _ = np.histogram(np.clip(conf, 0.5, 1.0), bins=CONFIDENCE_BINS)
        known = self.kept & ~np.isnan(self.truth)
        acc = float(np.mean(self.label[known] == self.truth[known])) if counted and known.any() else math.nan
        return {
            "pseudo_labels": int(self.kept.sum()) if counted else 0,
            "pseudo_label_accuracy": acc,
            "pseudo_label_candidates": len(conf),
            "confidence_hist": hist.astype(np.int64),
            "confidence_bins": CONFIDENCE_BINS.copy(),
        }


class PairSet:
    """Pairs as index rows ``(Nu, 2)`` into segments ``(M, S, D)``, indexed like the ``(Nu, 2, S, D)`` tensor.

    The benchmark's largest unlabeled sets (100 per label at 1,000 labels: 100,000 pairs, ~2 GB as a
    dense tensor) are a few thousand pool segments paired up; this holds the segments once and
    gathers a minibatch or a chunk only when it is read.
    """

    def __init__(self, segs: Tensor, ij: np.ndarray, rewards: np.ndarray | None = None):
        self.segs = segs  # (M, S, D)
        self.ij = torch.as_tensor(np.asarray(ij, np.int64).reshape(-1, 2), device=segs.device)  # (Nu, 2)
        self.rewards = rewards  # (M, S) true rewards, for the oracle's answers (report only)
        self.device = segs.device

    def truth(self, margin: int = 0) -> np.ndarray:
        """The oracle's ``y`` per pair over ``[margin, S - margin)`` (see :func:`pair_truth`); NaN if unknown."""
        if self.rewards is None:
            return np.full(len(self), np.nan, np.float32)
        ret = self.rewards[:, margin : self.rewards.shape[1] - margin].sum(1, dtype=np.float64)  # (M,)
        ij = self.ij.cpu().numpy()
        gap = ret[ij[:, 0]] - ret[ij[:, 1]]
        return np.where(gap > 0, 1.0, np.where(gap < 0, 0.0, np.nan)).astype(np.float32)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.ij), 2, *self.segs.shape[1:])

    def dim(self) -> int:
        return 4

    def __len__(self) -> int:
        return len(self.ij)

    def __getitem__(self, idx: Any) -> Tensor:
        if isinstance(idx, np.ndarray):
            idx = torch.as_tensor(idx, device=self.device)
        return self.segs[self.ij[idx]]  # (..., 2, S, D)

    def subset(self, idx: np.ndarray) -> PairSet:
        """The pairs ``idx`` as a PairSet over the same segments."""
        return PairSet(self.segs, self.ij[torch.as_tensor(idx, device=self.device)].cpu().numpy(), self.rewards)
