"""Semi-supervised reward learning: unlabeled pairs added to RewardEnsemble.fit through its hooks.

Methods (STRAPPER §5.2): ``pebble`` (labels only), ``pl`` (confident pseudo-labels), ``surf`` (PL +
temporal crop, Park et al. 2022), ``cr`` (consistency between two augmentations), ``fixmatch`` (weak
-> strong), and from ``learner/self_training.py`` ``ns`` (Noisy Student), ``strapper`` (self-training +
peer regularization, Eq. peerloss, with the config's peer knobs) and ``strapper-paper`` (Eq. peerloss read
literally). Every method trains the given model in place;
segments, label windows and schedules are described in ``learner/semi_base.py``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from learner import self_training
from learner.augment import (  # noqa: F401  (re-exported: the methods' building blocks)
    amplitude_scale,
    center_mask,
    crop_mask,
    crop_params,
    peer_extra_loss,
    peer_loss,
    pseudo_targets,
    window_mask,
)
from learner.config import SemiConfig
from learner.reward_model import LabeledStep, RewardEnsemble, bt_loss, pair_tensor
from learner.self_training import pseudo_label  # noqa: F401  (re-exported)
from learner.semi_base import (  # noqa: F401  (re-exported)
    FitData,
    augment,
    checksum,
    core_confidences,
    crop_weights,
    fit,
    unlabeled_ratio_for,
    unlabeled_set,
)
from learner.types import PairBatch
from learner.unlabeled import CONFIDENCE_BINS, PairSet, pair_truth  # noqa: F401

# ----- the methods -----

Method = Callable[[RewardEnsemble, FitData, SemiConfig, np.random.Generator], dict]
#: Semi-supervised reward-learning methods by name; add one with :func:`register`.
METHODS: dict[str, Method] = {}


def register(name: str) -> Callable[[Method], Method]:
    """Decorator adding a method to :data:`METHODS` under ``name``."""

    def deco(fn: Method) -> Method:
        METHODS[name] = fn
        return fn

    return deco


@register("pebble")
def pebble(model, data, cfg, rng) -> dict:
    """PEBBLE: the labeled pairs only, on their labeled window."""
    su = unlabeled_set(model, data, cfg, rng)
    return {**fit(model, data, rng), **su.report(np.zeros(0, np.float32), counted=False)}


def _pseudo_label_method(crop: bool) -> Method:
    def run(model, data, cfg, rng) -> dict:
        su = unlabeled_set(model, data, cfg, rng)
        center = center_mask(su.seg_len, cfg, model.device, data.margin)  # (S,)

        def extra(step: LabeledStep) -> Tensor:
            idx, seg = su.batch()
            r = model.pair_rewards(seg)  # (E, U, 2, S)
            with torch.no_grad():
                # SURF: each member pseudo-labels its own draw, from the uncropped core, no gradient.
                ret = (r * center).sum(-1)  # (E, U, 2)
                p = torch.sigmoid(ret[..., 0] - ret[..., 1])  # (E, U)
                target, keep = pseudo_targets(p, cfg.semi_threshold)
            su.record(idx, target, keep, p)
            if crop:
                r = r * crop_mask(*crop_params(p.shape, su.seg_len, cfg, rng, data.margin), su.seg_len, model.device)
            else:
                r = r * center
            ret = r.sum(-1)  # (E, U, 2)
            loss = bt_loss(ret[..., 0] - ret[..., 1], target, reduction="none")  # (E, U)
            return cfg.semi_lambda * (loss * keep).mean(1).sum()

        weights = crop_weights(data, cfg, rng, model.device) if crop else None
        metrics = fit(model, data, rng, crop=weights, extra_loss=extra if su else None)
        return {**metrics, **su.report(core_confidences(model, data, cfg)), **_kept(su)}

    return run


METHODS["pl"] = _pseudo_label_method(crop=False)
METHODS["surf"] = _pseudo_label_method(crop=True)
METHODS["pl"].__doc__ = "Pseudo-labeling (Lee 2013) as SURF does it: confident hard labels, no crop."
METHODS["surf"].__doc__ = "SURF: pseudo-labels from the core, trained on temporal crops (labeled too)."


@register("cr")
def cr(model, data, cfg, rng) -> dict:
    """Consistency regularization: MSE between P of two amplitude-scaled + cropped copies of a pair."""
    su = unlabeled_set(model, data, cfg, rng)

    def extra(step: LabeledStep) -> Tensor:
        _, seg = su.batch()
        (a, ma), (b, mb) = (augment(seg, model.obs_dim, cfg, rng, data.margin) for _ in range(2))
        p = torch.sigmoid(model.pair_logits(torch.cat([a, b], 1), torch.cat([ma, mb], 1)))  # (E, 2U)
        pa, pb = p.chunk(2, dim=1)  # (E, U) each
        return cfg.semi_lambda * ((pa - pb) ** 2).mean(1).sum()

    metrics = fit(model, data, rng, extra_loss=extra if su else None)
    return {**metrics, **su.report(core_confidences(model, data, cfg), counted=False)}


@register("fixmatch")
def fixmatch(model, data, cfg, rng) -> dict:
    """FixMatch: hard pseudo-label from a weak view (amplitude, core) kept at τ, learned on a strong one (+crop)."""
    su = unlabeled_set(model, data, cfg, rng)
    center = center_mask(su.seg_len, cfg, model.device, data.margin)  # (S,)

    def extra(step: LabeledStep) -> Tensor:
        idx, seg = su.batch()
        weak, _ = augment(seg, model.obs_dim, cfg, rng, data.margin, crop=False)
        with torch.no_grad():
            p = torch.sigmoid(model.pair_logits(weak, center))  # (E, U)
            target, keep = pseudo_targets(p, cfg.semi_threshold)
        su.record(idx, target, keep, p)
        strong, m = augment(seg, model.obs_dim, cfg, rng, data.margin)
        loss = bt_loss(model.pair_logits(strong, m), target, reduction="none")  # (E, U)
        return cfg.semi_lambda * (loss * keep).mean(1).sum()

    metrics = fit(model, data, rng, extra_loss=extra if su else None)
    return {**metrics, **su.report(core_confidences(model, data, cfg)), **_kept(su)}


def _kept(su) -> dict:
    """``pseudo_kept`` of an online pseudo-labeling fit: every pair kept at least once, with the P (one member's,
    at τ or beyond) that last kept it, as one "round" (what a watching sink samples, ``learner.watch``)."""
    rows, p = su.kept_pairs()
    return {"pseudo_kept": self_training.KeptPseudoLabels(rows, p, 1, len(su))} if len(rows) else {}


METHODS["ns"] = self_training.ns
METHODS["strapper"] = self_training.strapper
METHODS["strapper-paper"] = self_training.strapper_paper


def train_reward(
    method: str,
    model: RewardEnsemble,
    labeled: PairBatch,
    y: np.ndarray,
    unlabeled: PairBatch | PairSet | None,
    cfg: SemiConfig,
    rng: np.random.Generator,
    margin: int = 0,
    updates: int | None = None,
    on_update: Callable[[int], None] | None = None,
    fresh_teacher: bool = False,
) -> dict:
    """Train ``model`` in place with ``method`` on labels ``y`` plus ``unlabeled`` pairs.

    Segments are ``H + 2·margin`` steps, labels about the centre ``H``; ``updates`` minibatch updates
    per fit (None: PEBBLE's early stop). Returns ``fit``'s metrics plus ``pseudo_labels`` (distinct
    unlabeled pairs kept at τ: for pl/surf/fixmatch at least once during the fit, for ns/strapper(-paper)
    in the last round), ``pseudo_label_accuracy`` (against the oracle), ``pseudo_label_candidates``,
    ``confidence_hist`` / ``confidence_bins``, ``pseudo_kept`` (``self_training.KeptPseudoLabels``: for ns and
    strapper(-paper) the last round's kept pairs, for pl/surf/fixmatch those kept at least once) and, for ns
    and strapper(-paper), ``teacher_fit`` and per-round ``iterations``.
    ``on_update`` is called after every minibatch update (learning curves); ``fresh_teacher``: ns and
    strapper(-paper) fit their teacher from fresh weights (``LoopConfig.fresh_teacher``).
    """
    if method not in METHODS:
        raise ValueError(f"unknown reward-learning method {method!r}; valid: {', '.join(sorted(METHODS))}")
    if isinstance(unlabeled, PairSet):
        useg, truth = unlabeled, unlabeled.truth(margin)
    else:
        source = labeled.take(np.arange(0)) if unlabeled is None or len(unlabeled) == 0 else unlabeled
        useg, truth = pair_tensor(source, model.device), pair_truth(source, margin)
    data = FitData(labeled, y, useg, truth, margin, updates, on_update, fresh_teacher)
    return {"method": method, **METHODS[method](model, data, cfg, rng)}
