"""Self-training (STRAPPER Algorithm 1): a teacher fit to convergence pseudo-labels D_U, a student learns D_L ∪ D_U^k.

``ns`` is Noisy Student (the teacher labels clean pairs, only the student sees noise); ``strapper`` has
the teacher label augmented pairs and adds the peer term of Eq. peerloss to the student's loss. The
teacher gets the whole schedule before it labels anything; the student starts from the teacher
(Algorithm 1) unless ``semi_student_reinit``, and gets the whole schedule again. ``strapper`` reads the
peer knobs of ``SemiConfig`` (bound, α schedule, lr scale, unlabeled batch); ``strapper-paper`` runs
Eq. peerloss literally whatever they say.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from learner.augment import center_mask, peer_alpha, peer_extra_loss
from learner.config import PAPER_PEER, SemiConfig
from learner.reward_model import LabeledStep, RewardEnsemble
from learner.semi_base import FitData, augment, checksum, crop_weights, fit, fit_updates, unlabeled_set
from learner.unlabeled import PairSet

#: Pairs per no-grad chunk when a teacher pseudo-labels the unlabeled set.
_LABEL_CHUNK = 256


class KeptPseudoLabels(NamedTuple):
    """The pseudo-labels the last round's student trained on (``self_train``'s ``pseudo_kept``; what a watching
    sink samples, ``learner.watch``)."""

    index: np.ndarray  # (K,) int64 rows of the fit's unlabeled set kept at τ
    p: np.ndarray  # (K,) float32 the teacher's soft label P[left ≻ right] of each (on its augmented view)
    round: int  # the self-training round that kept them (1: the first)
    candidates: int  # unlabeled pairs that teacher labeled


@torch.inference_mode()
def pseudo_label(
    teacher: RewardEnsemble, useg: Tensor, cfg: SemiConfig, rng: np.random.Generator, augment_views: bool,
    margin: int = 0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Teacher's ensemble-mean soft labels ``P`` ``(Nu,)`` and confidences max(P, 1-P) ``(Nu,)``.

    With ``augment_views`` the teacher sees an amplitude-scaled, temporally cropped copy (STRAPPER §5.1);
    without, the uncropped core (SURF's pseudo-labeling window).
    """
    out = []
    core = center_mask(useg.shape[2], cfg, teacher.device, margin)  # (S,)
    for i in range(0, len(useg), _LABEL_CHUNK):
        seg, mask = useg[i : i + _LABEL_CHUNK], core  # (c, 2, S, D)
        if augment_views:
            seg, mask = augment(seg, teacher.obs_dim, cfg, rng, margin)
        out.append(torch.sigmoid(teacher.pair_logits(seg, mask)).mean(0))  # (c,)
    p = torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)
    return p, np.maximum(p, 1 - p)


def self_train(model: RewardEnsemble, data: FitData, cfg: SemiConfig, rng: np.random.Generator,
               teacher_aug: bool, student_amp: bool, alpha: float) -> dict:  # fmt: skip
    """Fit a teacher on D_L, then rounds of: pseudo-label D_U, train a student on D_L ∪ D_U^k, hand over."""
    if data.fresh_teacher:  # fresh weights and optimizer, drawn from the fit's own generator
        fresh = RewardEnsemble(model.obs_dim, model.act_dim, model.cfg, int(rng.integers(2**31)), str(model.device))
        model.load_state_dict(fresh.state_dict())
    teacher_fit = fit(model, data, rng)
    account = unlabeled_set(model, data, cfg, rng)
    teacher, rounds, conf, kept_last = model, [], np.zeros(0), None
    crop = crop_weights(data, cfg, rng, model.device)  # STRAPPER keeps SURF's crops of labeled pairs
    metrics: dict[str, Any] = dict(teacher_fit)
    for _ in range(cfg.semi_iterations):
        p, conf = pseudo_label(teacher, data.unlabeled, cfg, rng, augment_views=teacher_aug, margin=data.margin)
        kept = np.flatnonzero(conf >= cfg.semi_threshold)
        account.assign(kept, p[kept])
        # The kept pairs (K, 2, S, D) as a view when they are a PairSet (up to 100k pairs at 1,000 labels).
        uk = data.unlabeled.subset(kept) if isinstance(data.unlabeled, PairSet) else data.unlabeled[kept]
        pk = torch.as_tensor(p[kept], device=model.device)  # (K,)
        student = teacher
        if cfg.semi_student_reinit:
            seed = int(rng.integers(2**31))
            student = RewardEnsemble(model.obs_dim, model.act_dim, model.cfg, seed, str(model.device))
        su = unlabeled_set(student, data, cfg, rng, useg=uk, truth=data.truth[kept])
        total, base_lr = fit_updates(student, data), [g["lr"] for g in student.optimizer.param_groups]

        def extra(step: LabeledStep, student=student, su=su, pk=pk, total=total, base_lr=base_lr) -> Tensor:
            a = peer_alpha(step.step, total, alpha, cfg.semi_peer_warmup, cfg.semi_peer_ramp) if alpha else 0.0
            if cfg.semi_peer_lr_scale:  # Liu & Guo: lr / (1 + α_t); set before fit's optimizer.step of this update
                for g, lr in zip(student.optimizer.param_groups, base_lr, strict=True):
                    g["lr"] = lr / (1 + a)
            lu, yu = step.logits[:, :0], step.y[:, :0]  # (E, 0): no confident pseudo-label this round
            if su:
                idx, seg = su.batch()
                seg, mask = augment(seg, student.obs_dim, cfg, rng, data.margin, amp=student_amp)
                lu = student.pair_logits(seg, mask)  # (E, U)
                yu = pk[torch.as_tensor(idx, device=student.device)]  # (E, U) soft pseudo-labels
            # Peer samples n2 drawn independently from the mixed minibatch (D_L ∪ D_U^k).
            m = step.logits.shape[1] + lu.shape[1]
            n2 = torch.as_tensor(rng.integers(0, m, size=(lu.shape[0], m)), device=lu.device)  # (E, B+U)
            return peer_extra_loss(step.logits, step.y, lu, yu, n2, cfg.semi_lambda, a, cfg.semi_peer_bounded)

        before = checksum(teacher)
        try:
            metrics = fit(student, data, rng, crop=crop, extra_loss=extra)
        finally:  # the next fit of this model (the loop's next session) starts from reward_lr again
            for g, lr in zip(student.optimizer.param_groups, base_lr, strict=True):
                g["lr"] = lr
        correct = account.report(conf)
        rounds.append({"pseudo_labels": len(kept), "pseudo_label_accuracy": correct["pseudo_label_accuracy"],
                       "teacher_checksum": before, "student_checksum": checksum(student), **metrics})  # fmt: skip
        teacher = student  # the student of round k is the teacher of round k+1
        kept_last = KeptPseudoLabels(kept.astype(np.int64), p[kept].astype(np.float32), len(rounds), len(p))
    if teacher is not model:
        model.load_state_dict(teacher.state_dict())
    # The teacher's own fit to the labels, flat: how far the student's fit moved the model off them.
    return {**metrics, **account.report(conf), "teacher_train_accuracy": teacher_fit["train_accuracy"],
            "teacher_fit": teacher_fit, "iterations": rounds, "pseudo_kept": kept_last}  # fmt: skip


def ns(model, data, cfg, rng) -> dict:
    """Noisy Student: the teacher labels clean pairs; only the student sees noise (amplitude + crop)."""
    return self_train(model, data, cfg, rng, teacher_aug=False, student_amp=True, alpha=0.0)


def strapper(model, data, cfg, rng) -> dict:
    """STRAPPER: soft pseudo-labels of augmented pairs, student on crops with Eq. peerloss (α peer term)."""
    return self_train(model, data, cfg, rng, teacher_aug=True, student_amp=False, alpha=cfg.semi_peer_alpha)


def strapper_paper(model, data, cfg, rng) -> dict:
    """STRAPPER with Eq. peerloss read literally (:data:`PAPER_PEER`), whatever the config's peer knobs say;
    τ, μ, λ, crops and rounds still come from ``cfg``."""
    return strapper(model, data, replace(cfg, **PAPER_PEER), rng)
