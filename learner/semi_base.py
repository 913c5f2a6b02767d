"""What every semi-supervised method shares: a fit's data and schedule, the one fit call, augmentations.

Segments follow SURF: sampled ``H + 2·margin`` steps long, labeled on the centre ``[margin, S - margin)``;
a fit without crops trains on that window, a fit with crops on crops of ``H ± c`` steps anywhere in
the segment. Every fit runs the schedule it is given (``updates`` minibatch updates, or PEBBLE's
early-stopping epochs when None).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from torch import Tensor

from learner.augment import amplitude_scale, center_mask, crop_mask, crop_params, window_mask
from learner.config import SemiConfig
from learner.reward_model import RewardEnsemble
from learner.types import PairBatch
from learner.unlabeled import PairSet, UnlabeledSet

_DEFAULT = SemiConfig()


def unlabeled_ratio_for(budget: int, cfg: SemiConfig = _DEFAULT) -> int:
    """Unlabeled pairs to sample per labeled pair: 10, or 100 when the budget is ≥ 1000 (STRAPPER §5.1)."""
    return cfg.semi_large_budget_ratio if budget >= cfg.semi_large_budget else cfg.unlabeled_ratio


class FitData(NamedTuple):
    """What one fit trains on."""

    labeled: PairBatch  # N pairs of S steps
    y: np.ndarray  # (N,) labels (NaN skipped)
    unlabeled: Tensor | PairSet  # (Nu, 2, S, D) unlabeled pairs
    truth: np.ndarray  # (Nu,) the oracle's y of each unlabeled pair (NaN: a tie), for the report only
    margin: int  # steps on each side outside the labeled window
    updates: int | None  # minibatch updates per fit; None: PEBBLE's early-stopping epochs
    on_update: Callable[[int], None] | None = None  # called after every update of every fit
    fresh_teacher: bool = False  # self-training: the teacher starts from fresh weights (the loop's later sessions)

    @property
    def seg_len(self) -> int:
        return self.labeled.left.obs.shape[1]


# ----- the pieces every method shares -----


def unlabeled_set(model: RewardEnsemble, data: FitData, cfg: SemiConfig, rng: np.random.Generator,
                  useg: Tensor | None = None, truth: np.ndarray | None = None) -> UnlabeledSet:  # fmt: skip
    """The unlabeled pairs as per-member minibatches of ``μ·B`` pairs (B: ``semi_unlabeled_batch``'s)."""
    return UnlabeledSet(data.unlabeled if useg is None else useg, data.truth if truth is None else truth,
                        model.ensemble_size, cfg.semi_mu * labeled_batch(model, data, cfg), rng)  # fmt: skip


def labeled_batch(model: RewardEnsemble, data: FitData, cfg: SemiConfig) -> int:
    """B of the unlabeled minibatch μ·B: ``reward_batch_size`` ("fixed"), or the labeled minibatch fit draws,
    min(``reward_batch_size``, labels) ("labeled"; an epoch's last, ragged minibatch is not followed)."""
    if cfg.semi_unlabeled_batch == "fixed":
        return model.cfg.reward_batch_size
    return min(model.cfg.reward_batch_size, labeled_count(data))


def labeled_count(data: FitData) -> int:
    """Labels fit trains on (NaN, a skipped query, dropped)."""
    return int((~np.isnan(np.asarray(data.y, np.float64))).sum())


def fit_updates(model: RewardEnsemble, data: FitData) -> int:
    """Updates one fit runs: the schedule's ``updates``, or with PEBBLE's early stop the most it may run,
    ``reward_epochs`` passes of ceil(labels / batch) minibatches."""
    if data.updates is not None:
        return data.updates
    return model.cfg.reward_epochs * math.ceil(labeled_count(data) / model.cfg.reward_batch_size)


def core_confidences(model: RewardEnsemble, data: FitData, cfg: SemiConfig) -> np.ndarray:
    """max(P, 1-P) of the model's ensemble mean on every unlabeled pair's uncropped core, ``(Nu,)``."""
    if len(data.unlabeled) == 0:
        return np.zeros(0, np.float32)
    p = model.member_probs(data.unlabeled, center_mask(data.unlabeled.shape[2], cfg, model.device, data.margin))
    p = p.mean(0)
    return np.maximum(p, 1 - p)


def crop_weights(data: FitData, cfg: SemiConfig, rng: np.random.Generator, device: Any) -> Callable[..., Tensor]:
    """Labeled step weights: a fresh SURF crop per pair and minibatch, ``(E, b, 2, S)``."""
    return lambda e, b, s: crop_mask(*crop_params((e, b), s, cfg, rng, data.margin), s, device)


def fit(model: RewardEnsemble, data: FitData, rng: np.random.Generator, crop: Callable[..., Tensor] | None = None,
        **hooks: Any) -> dict:  # fmt: skip
    """One fit on the labels (+ ``hooks``), on crops or else on the labeled window, with the data's schedule."""
    window = window_mask(data.seg_len, data.margin, model.device)  # (S,)
    weights = crop if crop is not None else (lambda e, b, s: window)
    return model.fit(data.labeled, data.y, rng, step_weights=weights, window=window, updates=data.updates,
                     on_update=data.on_update, **hooks)


def checksum(model: RewardEnsemble) -> float:
    """Sum of every weight: tells whether a student started from its teacher."""
    return float(sum(p.detach().double().sum() for p in model.net.parameters()))


def augment(
    seg: Tensor, obs_dim: int, cfg: SemiConfig, rng: np.random.Generator, margin: int, amp: bool = True,
    crop: bool = True,
) -> tuple[Tensor, Tensor | None]:  # fmt: skip
    """Amplitude-scaled and/or cropped view of pairs ``(..., 2, S, D)``: (segments, crop mask or None)."""
    if amp:
        seg = amplitude_scale(seg, obs_dim, cfg, rng)
    if not crop:
        return seg, None
    s = seg.shape[-2]
    return seg, crop_mask(*crop_params(seg.shape[:-3], s, cfg, rng, margin), s, seg.device)  # (..., 2, S)
