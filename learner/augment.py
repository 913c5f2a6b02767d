"""Augmentations and losses for semi-supervised reward learning (pure functions on tensors).

SURF's temporal crop, STRAPPER's amplitude scaling, confident pseudo-label targets and the peer term
of Eq. peerloss.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from learner.config import SemiConfig
from learner.reward_model import bt_loss


def core_range(seg_len: int, cfg: SemiConfig, margin: int = 0) -> tuple[int, int]:
    """Steps ``[lo, hi)`` SURF pseudo-labels from and centres its crops on.

    With a margin (segments sampled ``H + 2w`` long, SURF's way) that is the labeled window
    ``[margin, S - margin)``; without one (``H``-long segments from elsewhere) the inner ``[w, S - w)``.
    """
    w = margin or cfg.semi_crop_window
    return (w, seg_len - w) if seg_len > 2 * w else (0, seg_len)


def crop_params(
    shape: tuple[int, ...], seg_len: int, cfg: SemiConfig, rng: np.random.Generator, margin: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """SURF temporal crop: length ~ U{C - c, ..., C + c} for the core's length C, start anywhere in [0, S).

    Starts are drawn per side (SURF) or once per pair (``semi_crop_aligned``). Returns ``starts``
    ``shape + (2,)`` and ``lengths`` ``shape``.
    """
    lo, hi = core_range(seg_len, cfg, margin)
    core = max(1, hi - lo)
    lengths = rng.integers(core - cfg.semi_crop_range, core + cfg.semi_crop_range + 1, size=shape)
    lengths = np.clip(lengths, 1, seg_len)
    sides = 1 if cfg.semi_crop_aligned else 2
    starts = rng.integers(0, seg_len - lengths[..., None] + 1, size=(*shape, sides))  # (..., 1 or 2)
    return (np.repeat(starts, 2, axis=-1) if sides == 1 else starts), lengths


def crop_mask(starts: np.ndarray, lengths: np.ndarray, seg_len: int, device: Any = "cpu") -> Tensor:
    """0/1 step weights ``(..., 2, S)`` that keep ``[start, start + length)`` of each segment."""
    t = torch.arange(seg_len, device=device)  # (S,)
    s = torch.as_tensor(starts, device=device)[..., None]  # (..., 2, 1)
    ln = torch.as_tensor(lengths, device=device)[..., None, None]  # (..., 1, 1)
    return ((t >= s) & (t < s + ln)).float()  # (..., 2, S)


def center_mask(seg_len: int, cfg: SemiConfig, device: Any = "cpu", margin: int = 0) -> Tensor:
    """Step weights ``(S,)`` of the uncropped core that SURF pseudo-labels from (:func:`core_range`)."""
    lo, hi = core_range(seg_len, cfg, margin)
    m = torch.zeros(seg_len, device=device)
    m[lo:hi] = 1.0
    return m


def window_mask(seg_len: int, margin: int, device: Any = "cpu") -> Tensor:
    """Step weights ``(S,)`` of the labeled window ``[margin, S - margin)``: what a label is about."""
    m = torch.zeros(seg_len, device=device)
    m[margin : seg_len - margin] = 1.0
    return m


def amplitude_scale(seg: Tensor, obs_dim: int, cfg: SemiConfig, rng: np.random.Generator) -> Tensor:
    """Multiply each segment's states by one z ~ U[amp_low, amp_high]; actions are left alone."""
    z = rng.uniform(cfg.semi_amp_low, cfg.semi_amp_high, size=seg.shape[:-2])  # (..., 2) one per segment
    scale = torch.ones(*seg.shape[:-2], 1, seg.shape[-1], device=seg.device)  # (..., 2, 1, D)
    scale[..., :obs_dim] = torch.as_tensor(z, dtype=seg.dtype, device=seg.device)[..., None, None]
    return seg * scale


def pseudo_targets(p: Tensor, tau: float) -> tuple[Tensor, Tensor]:
    """Hard pseudo-labels ``1[p > 0.5]`` and the 0/1 mask of confident ones, max(p, 1-p) ≥ τ."""
    return (p > 0.5).float(), (torch.maximum(p, 1 - p) >= tau).float()


#: ε of the bounded peer cross-entropy, −log(P + ε): Liu & Guo's peer-loss code (``CrossEntropyLossStable``).
PEER_EPS = 1e-5


def stable_bt_loss(logits: Tensor, y: Tensor, eps: float = PEER_EPS) -> Tensor:
    """Per-pair ``−(y·log(P + ε) + (1 − y)·log(1 − P + ε))``, ``P = σ(logits)``: in ``[−log(1 + ε), −log ε]``.

    Equals :func:`bt_loss` (``reduction="none"``) to within ε/min(P, 1 − P); unlike it, bounded as P → 0 or 1.
    """
    y = torch.as_tensor(y, dtype=logits.dtype, device=logits.device).expand_as(logits)
    # σ(-l) rather than 1 - σ(l): the same value without cancellation when P is near 1.
    return -(y * torch.log(torch.sigmoid(logits) + eps) + (1 - y) * torch.log(torch.sigmoid(-logits) + eps))


def peer_loss(logits: Tensor, y: Tensor, peer_idx: Tensor, bounded: bool = False) -> Tensor:
    """Peer term E[ℓ(P(σ_n1), ỹ_n2)]: each pair's logit against the label of pair ``peer_idx``.

    ``logits``, ``y``, ``peer_idx`` are ``(E, M)``; per-member means are summed, as in ``fit``. ``bounded``:
    ℓ is :func:`stable_bt_loss` (each pair's term at most −log ε) instead of the exact, unbounded CE.
    """
    peer_y = torch.gather(y, 1, peer_idx)  # (E, M)
    per_pair = stable_bt_loss(logits, peer_y) if bounded else bt_loss(logits, peer_y, reduction="none")
    return per_pair.mean(1).sum()


def peer_extra_loss(
    lab_logits: Tensor,
    lab_y: Tensor,
    u_logits: Tensor,
    u_y: Tensor,
    peer_idx: Tensor,
    lam: float,
    alpha: float,
    bounded: bool = False,
) -> Tensor:
    """What Eq. peerloss adds to fit's labeled loss: ``λ·E_DU ℓ(P, y^k) − α·E ℓ(P(σ_n1), ỹ_n2)``.

    n1 runs over the mixed minibatch D_L ∪ D_U^k, ``(E, B+U)``; ``peer_idx`` ``(E, B+U)`` picks n2. Each term
    is a per-member mean (labeled over B in ``fit``, pseudo-labeled over U, peer over B+U), so against one
    labeled pair the peer weight is α·B/(B+U), not α as in the equation's single mean over D̃.
    """
    logits, y = torch.cat([lab_logits, u_logits], 1), torch.cat([lab_y, u_y], 1)  # (E, B+U)
    extra = logits.new_zeros(())
    if u_logits.shape[1]:
        extra = lam * bt_loss(u_logits, u_y, reduction="none").mean(1).sum()
    return extra - alpha * peer_loss(logits, y, peer_idx, bounded) if alpha else extra


def peer_alpha(step: int, total: int, alpha: float, warmup: float, ramp: float) -> float:
    """α at update ``step`` (0-based) of ``total``: 0 for the first ``warmup·total``, then linear up to ``alpha``
    over the next ``ramp·total``, then ``alpha`` (Liu & Guo's schedule; warmup = ramp = 0 is Eq. peerloss's)."""
    start, length = warmup * total, ramp * total
    if step < start:
        return 0.0
    if step < start + length:
        return alpha * (step - start) / length
    return alpha
