"""Semi-supervised reward learning: unlabeled pairs added to RewardEnsemble.fit through its hooks.

Methods (STRAPPER §5.2): ``pebble`` (labels only), ``pl`` (confident pseudo-labels), ``surf`` (PL +
temporal crop, Park et al. 2022), ``cr`` (consistency between two augmentations), ``fixmatch`` (weak
-> strong), ``ns`` (Noisy Student) and ``strapper`` (self-training + peer regularization, Eq. peerloss).
Every method trains the given model in place; unlabeled segments may be longer than labeled ones
(SURF samples ``H + 2·semi_crop_window`` steps), all segments of one set share a length.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from learner.augment import (  # noqa: F401  (re-exported: the methods' building blocks)
    amplitude_scale,
    center_mask,
    crop_mask,
    crop_params,
    peer_extra_loss,
    peer_loss,
    pseudo_targets,
)
from learner.config import SemiConfig
from learner.reward_model import LabeledStep, RewardEnsemble, bt_loss, pair_tensor
from learner.types import PairBatch

#: Pairs per no-grad chunk when a teacher pseudo-labels the unlabeled set.
_LABEL_CHUNK = 256
#: Confidence histogram edges, max(P, 1-P) in [0.5, 1].
CONFIDENCE_BINS = np.linspace(0.5, 1.0, 11)


_DEFAULT = SemiConfig()


def unlabeled_ratio_for(budget: int, cfg: SemiConfig = _DEFAULT) -> int:
    """Unlabeled pairs to sample per labeled pair: 10, or 100 when the budget is ≥ 1000 (STRAPPER §5.1)."""
    return cfg.semi_large_budget_ratio if budget >= cfg.semi_large_budget else cfg.unlabeled_ratio


# ----- the pieces every method shares -----


class _Unlabeled:
    """Per-member shuffled minibatches of unlabeled pairs (SURF ``shuffle_dataset``), plus the
    confidences max(P, 1-P) seen during the last epoch, for the metrics."""

    def __init__(self, model: RewardEnsemble, y: np.ndarray, useg: Tensor, cfg: SemiConfig, rng: np.random.Generator):
        bs = model.cfg.reward_batch_size
        self.useg, self.seg_len, self.rng, self.e = useg, useg.shape[2], rng, model.ensemble_size
        self.b = min(cfg.semi_mu * bs, len(useg))
        self.perm, self.pos = self._shuffle(), 0
        steps_per_epoch = math.ceil(int((~np.isnan(np.asarray(y, np.float64))).sum()) / bs)
        self.seen: deque[np.ndarray] = deque(maxlen=max(1, steps_per_epoch))

    def __bool__(self) -> bool:
        return self.b > 0

    def _shuffle(self) -> np.ndarray:
        return np.stack([self.rng.permutation(len(self.useg)) for _ in range(self.e)])  # (E, Nu)

    def batch(self) -> tuple[np.ndarray, Tensor]:
        if self.pos + self.b > len(self.useg):
            self.perm, self.pos = self._shuffle(), 0
        self.pos += self.b
        idx = self.perm[:, self.pos - self.b : self.pos]  # (E, U)
        return idx, self.useg[idx]  # (E, U, 2, S, D)

    def log(self, p: Tensor) -> None:
        self.seen.append(torch.maximum(p, 1 - p).detach().flatten().cpu().numpy())

    def confidences(self) -> np.ndarray:
        return np.concatenate(list(self.seen)) if self.seen else np.zeros(0, np.float32)


def _report(conf: np.ndarray, cfg: SemiConfig, counted: bool = True) -> dict[str, Any]:
    hist, _ = np.histogram(np.clip(conf, 0.5, 1.0), bins=CONFIDENCE_BINS)
    return {
        "pseudo_labels": int((conf >= cfg.semi_threshold).sum()) if counted else 0,
        "pseudo_label_candidates": int(conf.size),
        "confidence_hist": hist.astype(np.int64),
        "confidence_bins": CONFIDENCE_BINS.copy(),
    }


def _crop_weights(cfg: SemiConfig, rng: np.random.Generator, device: Any) -> Callable[..., Tensor]:
    return lambda e, b, h: crop_mask(*crop_params((e, b), h, cfg, rng), h, device)  # (E, b, 2, H)


def _fit(
    model: RewardEnsemble,
    labeled: PairBatch,
    y: np.ndarray,
    rng: np.random.Generator,
    cfg: SemiConfig,
    **hooks: Any,
) -> dict:
    if cfg.semi_epochs is None:
        return model.fit(labeled, y, rng, **hooks)
    return model.fit(labeled, y, rng, epochs=cfg.semi_epochs, target_accuracy=math.inf, **hooks)


def _checksum(model: RewardEnsemble) -> float:
    return float(sum(p.detach().double().sum() for p in model.net.parameters()))


# ----- the methods -----

Method = Callable[[RewardEnsemble, PairBatch, np.ndarray, Tensor, SemiConfig, np.random.Generator], dict]
#: Semi-supervised reward-learning methods by name; add one with :func:`register`.
METHODS: dict[str, Method] = {}


def register(name: str) -> Callable[[Method], Method]:
    """Decorator adding a method to :data:`METHODS` under ``name``."""

    def deco(fn: Method) -> Method:
        METHODS[name] = fn
        return fn

    return deco


@register("pebble")
def pebble(model, labeled, y, useg, cfg, rng) -> dict:
    """PEBBLE: the labeled pairs only."""
    return {**_fit(model, labeled, y, rng, cfg), **_report(np.zeros(0), cfg)}


def _pseudo_label_method(crop: bool) -> Method:
    def run(model, labeled, y, useg, cfg, rng) -> dict:
        su = _Unlabeled(model, y, useg, cfg, rng)
        center = center_mask(su.seg_len, cfg, model.device)  # (S,)

        def extra(step: LabeledStep) -> Tensor:
            _, seg = su.batch()
            r = model.pair_rewards(seg)  # (E, U, 2, S)
            with torch.no_grad():
                # SURF: each member pseudo-labels its own draw, from the uncropped core, no gradient.
                ret = (r * center if crop else r).sum(-1)  # (E, U, 2)
                p = torch.sigmoid(ret[..., 0] - ret[..., 1])  # (E, U)
                target, keep = pseudo_targets(p, cfg.semi_threshold)
            su.log(p)
            if crop:
                r = r * crop_mask(*crop_params(p.shape, su.seg_len, cfg, rng), su.seg_len, model.device)
            ret = r.sum(-1)  # (E, U, 2)
            loss = bt_loss(ret[..., 0] - ret[..., 1], target, reduction="none")  # (E, U)
            return cfg.semi_lambda * (loss * keep).mean(1).sum()

        weights = _crop_weights(cfg, rng, model.device) if crop else None
        metrics = _fit(model, labeled, y, rng, cfg, extra_loss=extra if su else None, step_weights=weights)
        return {**metrics, **_report(su.confidences(), cfg)}

    return run


METHODS["pl"] = _pseudo_label_method(crop=False)
METHODS["surf"] = _pseudo_label_method(crop=True)
METHODS["pl"].__doc__ = "Pseudo-labeling (Lee 2013) as SURF does it: confident hard labels, no crop."
METHODS["surf"].__doc__ = "SURF: pseudo-labels from the core, trained on temporal crops (labeled too)."


def _augment(
    seg: Tensor, obs_dim: int, cfg: SemiConfig, rng: np.random.Generator, amp: bool = True, crop: bool = True
) -> tuple[Tensor, Tensor | None]:
    """Amplitude-scaled and/or cropped view of pairs ``(..., 2, S, D)``: (segments, crop mask or None)."""
    if amp:
        seg = amplitude_scale(seg, obs_dim, cfg, rng)
    if not crop:
        return seg, None
    s = seg.shape[-2]
    return seg, crop_mask(*crop_params(seg.shape[:-3], s, cfg, rng), s, seg.device)  # (..., 2, S)


@register("cr")
def cr(model, labeled, y, useg, cfg, rng) -> dict:
    """Consistency regularization: MSE between P of two amplitude-scaled + cropped copies of a pair."""
    su = _Unlabeled(model, y, useg, cfg, rng)

    def extra(step: LabeledStep) -> Tensor:
        _, seg = su.batch()
        (a, ma), (b, mb) = _augment(seg, model.obs_dim, cfg, rng), _augment(seg, model.obs_dim, cfg, rng)
        p = torch.sigmoid(model.pair_logits(torch.cat([a, b], 1), torch.cat([ma, mb], 1)))  # (E, 2U)
        pa, pb = p.chunk(2, dim=1)  # (E, U) each
        su.log(pa)
        return cfg.semi_lambda * ((pa - pb) ** 2).mean(1).sum()

    metrics = _fit(model, labeled, y, rng, cfg, extra_loss=extra if su else None)
    return {**metrics, **_report(su.confidences(), cfg, counted=False)}


@register("fixmatch")
def fixmatch(model, labeled, y, useg, cfg, rng) -> dict:
    """FixMatch: hard pseudo-label from a weak view (amplitude) kept at τ, learned on a strong one (+crop)."""
    su = _Unlabeled(model, y, useg, cfg, rng)

    def extra(step: LabeledStep) -> Tensor:
        _, seg = su.batch()
        weak, _ = _augment(seg, model.obs_dim, cfg, rng, crop=False)
        with torch.no_grad():
            p = torch.sigmoid(model.pair_logits(weak))  # (E, U)
            target, keep = pseudo_targets(p, cfg.semi_threshold)
        su.log(p)
        strong, m = _augment(seg, model.obs_dim, cfg, rng)
        loss = bt_loss(model.pair_logits(strong, m), target, reduction="none")  # (E, U)
        return cfg.semi_lambda * (loss * keep).mean(1).sum()

    metrics = _fit(model, labeled, y, rng, cfg, extra_loss=extra if su else None)
    return {**metrics, **_report(su.confidences(), cfg)}


@torch.inference_mode()
def pseudo_label(
    teacher: RewardEnsemble, useg: Tensor, cfg: SemiConfig, rng: np.random.Generator, augment: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Teacher's ensemble-mean soft labels ``P`` ``(Nu,)`` and confidences max(P, 1-P) ``(Nu,)``.

    With ``augment`` the teacher sees an amplitude-scaled, temporally cropped copy (STRAPPER §4.1).
    """
    out = []
    for i in range(0, len(useg), _LABEL_CHUNK):
        seg, mask = useg[i : i + _LABEL_CHUNK], None  # (c, 2, S, D)
        if augment:
            seg, mask = _augment(seg, teacher.obs_dim, cfg, rng)
        out.append(torch.sigmoid(teacher.pair_logits(seg, mask)).mean(0))  # (c,)
    p = torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)
    return p, np.maximum(p, 1 - p)


def _self_training(model, labeled, y, useg, cfg, rng, teacher_aug: bool, student_amp: bool, alpha: float) -> dict:
    """Fit a teacher on D_L, then rounds of: pseudo-label D_U, train a student on D_L ∪ D_U^k, hand over."""
    teacher_fit = _fit(model, labeled, y, rng, cfg)
    teacher, rounds, conf = model, [], np.zeros(0)
    crop = _crop_weights(cfg, rng, model.device)  # STRAPPER keeps SURF's crops of labeled pairs
    metrics: dict[str, Any] = dict(teacher_fit)
    for _ in range(cfg.semi_iterations):
        p, conf = pseudo_label(teacher, useg, cfg, rng, augment=teacher_aug)
        kept = np.flatnonzero(conf >= cfg.semi_threshold)
        uk, pk = useg[kept], torch.as_tensor(p[kept], device=model.device)  # (K, 2, S, D), (K,)
        student = teacher
        if cfg.semi_student_reinit:
            student = RewardEnsemble(
                model.obs_dim, model.act_dim, model.cfg, int(rng.integers(2**31)), str(model.device)
            )
        su = _Unlabeled(student, y, uk, cfg, rng)

        def extra(step: LabeledStep, student=student, su=su, pk=pk) -> Tensor:
            lu, yu = step.logits[:, :0], step.y[:, :0]  # (E, 0): no confident pseudo-label this round
            if su:
                idx, seg = su.batch()
                seg, mask = _augment(seg, student.obs_dim, cfg, rng, amp=student_amp)
                lu = student.pair_logits(seg, mask)  # (E, U)
                yu = pk[torch.as_tensor(idx, device=student.device)]  # (E, U) soft pseudo-labels
                su.log(torch.sigmoid(lu))
            # Peer samples n2 drawn independently from the mixed minibatch (D_L ∪ D_U^k).
            m = step.logits.shape[1] + lu.shape[1]
            n2 = torch.as_tensor(rng.integers(0, m, size=(lu.shape[0], m)), device=lu.device)  # (E, B+U)
            return peer_extra_loss(step.logits, step.y, lu, yu, n2, cfg.semi_lambda, alpha)

        before = _checksum(teacher)
        metrics = _fit(student, labeled, y, rng, cfg, extra_loss=extra, step_weights=crop)
        rounds.append(
            {"pseudo_labels": len(kept), "teacher_checksum": before, "student_checksum": _checksum(student), **metrics}
        )
        teacher = student  # the student of round k is the teacher of round k+1
    if teacher is not model:
        model.load_state_dict(teacher.state_dict())
    return {**metrics, **_report(conf, cfg), "teacher_fit": teacher_fit, "iterations": rounds}


@register("ns")
def ns(model, labeled, y, useg, cfg, rng) -> dict:
    """Noisy Student: the teacher labels clean pairs; only the student sees noise (amplitude + crop)."""
    return _self_training(model, labeled, y, useg, cfg, rng, teacher_aug=False, student_amp=True, alpha=0.0)


@register("strapper")
def strapper(model, labeled, y, useg, cfg, rng) -> dict:
    """STRAPPER: soft pseudo-labels of augmented pairs, student on crops with Eq. peerloss (α peer term)."""
    return _self_training(
        model, labeled, y, useg, cfg, rng, teacher_aug=True, student_amp=False, alpha=cfg.semi_peer_alpha
    )


def train_reward(
    method: str,
    model: RewardEnsemble,
    labeled: PairBatch,
    y: np.ndarray,
    unlabeled: PairBatch | None,
    cfg: SemiConfig,
    rng: np.random.Generator,
) -> dict:
    """Train ``model`` in place with ``method`` on labels ``y`` plus ``unlabeled`` pairs.

    Returns ``fit``'s metrics plus ``pseudo_labels`` (kept at τ), ``pseudo_label_candidates``,
    ``confidence_hist`` / ``confidence_bins`` (max(P, 1-P) of the last pass) and, for ns and
    strapper, ``teacher_fit`` and per-round ``iterations``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown reward-learning method {method!r}; valid: {', '.join(sorted(METHODS))}")
    empty = unlabeled is None or len(unlabeled) == 0
    useg = pair_tensor(labeled.take(np.arange(0)) if empty else unlabeled, model.device)  # (Nu, 2, S, D)
    return {"method": method, **METHODS[method](model, labeled, y, useg, cfg, rng)}
