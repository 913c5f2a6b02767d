"""Reward ensemble r̂(s, a) learned from segment preferences with the Bradley–Terry model (PEBBLE).

All E members live in one ``learner.nets.EnsembleMLP`` (one ``(E, in, out)`` tensor per layer), so a
forward pass of the whole ensemble is one ``ensemble_linear`` per layer (a GEMM per member, which MKL
runs faster than one batched ``bmm``), with no Python loop in the caller.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from learner.config import RewardConfig
from learner.nets import EnsembleMLP
from learner.types import PairBatch

#: Rows (state-action steps) per forward chunk in no-grad inference; bounds activation memory.
_CHUNK_ROWS = 1 << 15


def bt_loss(logits: Tensor, y: Tensor, reduction: str = "mean") -> Tensor:
    """Cross-entropy of Bradley–Terry ``P = sigmoid(logits)`` against soft targets ``y = P[left ≻ right]``.

    ``reduction`` is ``"mean"`` (over all elements) or ``"none"``; ``y`` broadcasts against ``logits``.
    """
    y = torch.as_tensor(y, dtype=logits.dtype, device=logits.device).expand_as(logits)
    # -(y log σ(l) + (1-y) log σ(-l)), computed stably; y=0.5 is B-Pref's "equal" soft target.
    return F.binary_cross_entropy_with_logits(logits, y, reduction=reduction)


def pair_tensor(pairs: PairBatch, device: str | torch.device = "cpu") -> Tensor:
    """Stack a PairBatch into one float32 tensor ``(N, 2, H, obs_dim + act_dim)``; index 0 is left."""
    left = np.concatenate([pairs.left.obs, pairs.left.actions], axis=-1)  # (N, H, D)
    right = np.concatenate([pairs.right.obs, pairs.right.actions], axis=-1)  # (N, H, D)
    return torch.as_tensor(np.stack([left, right], axis=1), dtype=torch.float32, device=device)


class LabeledStep(NamedTuple):
    """What :meth:`RewardEnsemble.fit` hands its ``extra_loss`` hook for each minibatch."""

    logits: Tensor  # (E, B) labeled-pair logits of this minibatch, with grad
    y: Tensor  # (E, B) their labels (each member draws its own pairs)
    step: int  # minibatch counter within this fit call


#: Adds a loss (a scalar tensor, already weighted) to each minibatch; semi.py builds these.
ExtraLoss = Callable[[LabeledStep], Tensor]
#: Returns step weights ``(E, B, 2, H)`` for the labeled minibatch (e.g. temporal-crop masks).
StepWeights = Callable[[int, int, int], Tensor]


class RewardEnsemble:
    """Ensemble of reward MLPs ``r̂(s, a)`` trained on preferences; ``P[left ≻ right] = σ(R_l − R_r)``."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: RewardConfig, seed: int, device: str = "cpu"):
        self.obs_dim, self.act_dim, self.cfg = obs_dim, act_dim, cfg
        self.device = torch.device(device)
        gen = torch.Generator().manual_seed(seed)
        self.net = EnsembleMLP(
            cfg.reward_ensemble_size, obs_dim + act_dim, 1, cfg.reward_hidden_dim, cfg.reward_hidden_depth,
            generator=gen, slope=cfg.reward_leaky_slope, tanh_output=True, scalar=True,
        ).to(self.device)  # r̂(s, a) in [-1, 1], as B-Pref's gen_net(activation="tanh")
        # One Adam over the batched tensors equals E separate Adams: its update is elementwise.
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.reward_lr)

    @property
    def ensemble_size(self) -> int:
        return self.cfg.reward_ensemble_size

    # ----- forward passes (tensors, gradients flow) -----

    def pair_rewards(self, seg: Tensor) -> Tensor:
        """Per-step rewards ``(E, N, 2, H)`` of pairs ``seg`` ``(N, 2, H, D)`` or ``(E, N, 2, H, D)``."""
        n, h, d = seg.shape[-4], seg.shape[-2], seg.shape[-1]
        x = seg.reshape(-1, d) if seg.dim() == 4 else seg.reshape(seg.shape[0], -1, d)  # (M, D) / (E, M, D)
        return self.net(x).view(self.ensemble_size, n, 2, h)  # (E, M) -> (E, N, 2, H)

    def pair_logits(self, seg: Tensor, mask: Tensor | None = None) -> Tensor:
        """Logits ``R_left − R_right`` ``(E, N)`` of pairs ``seg`` ``(N, 2, H, D)`` or ``(E, N, 2, H, D)``.

        ``mask`` (broadcastable to ``(E, N, 2, H)``) weights each step's reward, e.g. a temporal crop.
        """
        r = self.pair_rewards(seg)  # (E, N, 2, H)
        ret = (r if mask is None else r * mask).sum(-1)  # (E, N, 2)
        return ret[..., 0] - ret[..., 1]  # (E, N)

    def segment_returns(self, obs: Tensor, act: Tensor, mask: Tensor | None = None) -> Tensor:
        """Summed predicted reward ``(E, N)`` of segments ``obs`` ``(N, H, obs)``, ``act`` ``(N, H, act)``."""
        x = torch.cat([obs, act], dim=-1)  # (N, H, D) or (E, N, H, D)
        lead, (h, d) = x.shape[:-2], x.shape[-2:]
        r = self.net(x.reshape(-1, d) if x.dim() == 3 else x.reshape(x.shape[0], -1, d))  # (E, M)
        r = r.view(self.ensemble_size, lead[-1], h)  # (E, N, H)
        return (r if mask is None else r * mask).sum(-1)  # (E, N)

    def logits(self, obs_l: Tensor, act_l: Tensor, obs_r: Tensor, act_r: Tensor) -> Tensor:
        """Bradley–Terry logits ``R_left − R_right`` ``(E, N)`` (one forward pass for both sides)."""
        left = torch.cat([obs_l, act_l], dim=-1)
        right = torch.cat([obs_r, act_r], dim=-1)
        return self.pair_logits(torch.stack([left, right], dim=-3))  # (..., N, 2, H, D)

    def prob_left(self, obs_l: Tensor, act_l: Tensor, obs_r: Tensor, act_r: Tensor) -> Tensor:
        """``P[left ≻ right] = sigmoid(R_left − R_right)`` per member, ``(E, N)``."""
        return torch.sigmoid(self.logits(obs_l, act_l, obs_r, act_r))

    # ----- inference on numpy data (no grad, chunked) -----

    @torch.inference_mode()
    def predict(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Ensemble-mean reward ``(B,)`` of transitions ``obs`` ``(B, obs_dim)``, ``act`` ``(B, act_dim)``."""
        out = np.empty(len(obs), dtype=np.float32)
        for i in range(0, len(obs), _CHUNK_ROWS):
            sa = np.concatenate([obs[i : i + _CHUNK_ROWS], act[i : i + _CHUNK_ROWS]], axis=-1)
            x = torch.as_tensor(sa, dtype=torch.float32, device=self.device)  # (b, D)
            out[i : i + len(x)] = self.net(x).mean(0).cpu().numpy()  # (E, b) -> (b,)
        return out

    @torch.inference_mode()
    def member_probs(self, pairs: PairBatch | Tensor | Any, mask: Tensor | None = None) -> np.ndarray:
        """``P[left ≻ right]`` of every member, ``(E, N)``, for a PairBatch or a ``(N, 2, H, D)`` tensor.

        ``mask`` weights steps: ``(N, 2, H)`` per pair, or ``(H,)`` for all (a label window).
        """
        seg = pair_tensor(pairs, self.device) if isinstance(pairs, PairBatch) else pairs  # a tensor or PairSet
        n, h = seg.shape[0], seg.shape[2]
        step = max(1, _CHUNK_ROWS // (2 * h))
        per_pair = mask is not None and mask.dim() >= 3  # (N, 2, H) masks follow the chunks; (H,) ones broadcast
        out = [
            torch.sigmoid(self.pair_logits(seg[i : i + step], mask[i : i + step] if per_pair else mask))
            for i in range(0, n, step)
        ]
        return torch.cat(out, dim=1).cpu().numpy() if out else np.zeros((self.ensemble_size, 0), np.float32)

    def accuracy(self, pairs: PairBatch, y: np.ndarray) -> float:
        """Share of hard labels (0/1) the ensemble-mean P gets right; NaN when there is none.

        Equal (0.5) and skipped (NaN) labels are left out: an equal label has no side to get right.
        """
        y = np.asarray(y, dtype=np.float64)
        hard = (y == 0.0) | (y == 1.0)
        if not hard.any():
            return math.nan
        p = self.member_probs(pairs.take(np.flatnonzero(hard))).mean(0)  # (n,)
        return float(np.mean((p > 0.5) == (y[hard] > 0.5)))

    def disagreement(self, pairs: PairBatch) -> np.ndarray:
        """Std of ``P[left ≻ right]`` across members, ``(N,)`` (B-Pref ``get_rank_probability``)."""
        return self.member_probs(pairs).std(0)

    def entropy(self, pairs: PairBatch) -> np.ndarray:
        """Binary entropy (nats) of the ensemble-mean ``P[left ≻ right]``, ``(N,)``."""
        p = np.clip(self.member_probs(pairs).mean(0).astype(np.float64), 1e-12, 1 - 1e-12)
        return -(p * np.log(p) + (1 - p) * np.log(1 - p))

    # ----- training -----

    def fit(
        self,
        pairs: PairBatch,
        y: np.ndarray,
        rng: np.random.Generator,
        extra_loss: ExtraLoss | None = None,
        step_weights: StepWeights | None = None,
        epochs: int | None = None,
        target_accuracy: float | None = None,
        updates: int | None = None,
        window: Tensor | None = None,
        on_update: Callable[[int], None] | None = None,
    ) -> dict[str, float]:
        """Train each member on its own shuffled order of the labels (NaN dropped), as PEBBLE.

        Two schedules: ``updates`` minibatch updates exactly (SURF's, no early stop), or else
        PEBBLE's: up to ``epochs`` passes, stopping once an epoch's running train accuracy exceeds
        ``target_accuracy``.

        Args:
            extra_loss: adds a loss term per minibatch (semi.py's unlabeled losses).
            step_weights: ``(E, B, H) -> (E, B, 2, H)`` weights of labeled steps (temporal crops).
            epochs: most passes over the labels (default ``reward_epochs``).
            target_accuracy: stop once an epoch's train accuracy exceeds it (default
                ``reward_target_accuracy``; ``math.inf`` never stops early).
            updates: run exactly this many minibatch updates (then ``epochs`` and the target are unused).
            window: ``(H,)`` 0/1 steps the labels are about (SURF's centre); the final train accuracy
                is measured on it, uncropped. None: every step.
            on_update: called with the update count after every update (learning curves).

        Returns:
            ``loss`` (mean of the last epoch's minibatches), ``train_accuracy`` (the ensemble mean's
            accuracy on the hard labels after the last update, on ``window``), ``updates`` and
            ``epochs`` run.
        """
        y = np.asarray(y, dtype=np.float32)
        keep = np.flatnonzero(~np.isnan(y))
        metrics = {"loss": math.nan, "train_accuracy": math.nan, "epochs": 0, "updates": 0}
        if len(keep) == 0:
            return metrics
        seg = pair_tensor(pairs.take(keep), self.device)  # (N, 2, H, D)
        yt = torch.as_tensor(y[keep], device=self.device)  # (N,)
        n, h = seg.shape[0], seg.shape[2]
        e, bs = self.ensemble_size, self.cfg.reward_batch_size
        target = self.cfg.reward_target_accuracy if target_accuracy is None else target_accuracy
        max_epochs = math.inf if updates is not None else (epochs if epochs is not None else self.cfg.reward_epochs)
        step, epoch = 0, 0
        while epoch < max_epochs and (updates is None or step < updates):
            # B-Pref: each member walks its own permutation of the labels every epoch.
            perm = torch.as_tensor(np.stack([rng.permutation(n) for _ in range(e)]), device=self.device)
            loss_sum, correct, hard_total, batches = 0.0, 0, 0, 0
            for start in range(0, n, bs):
                if updates is not None and step >= updates:
                    break
                idx = perm[:, start : start + bs]  # (E, b)
                yb = yt[idx]  # (E, b)
                mask = None if step_weights is None else step_weights(e, idx.shape[1], h)
                logits = self.pair_logits(seg[idx], mask)  # (E, b)
                # Sum over members of each member's mean loss, as B-Pref's `loss += curr_loss`.
                loss = bt_loss(logits, yb, reduction="none").mean(1).sum()
                if extra_loss is not None:
                    loss = loss + extra_loss(LabeledStep(logits, yb, step))
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                with torch.no_grad():
                    hard = yb != 0.5
                    correct += int(((logits > 0) == (yb > 0.5))[hard].sum())
                    hard_total += int(hard.sum())
                loss_sum += float(loss.detach()) / e
                batches += 1
                step += 1
                if on_update is not None:
                    on_update(step)
            epoch += 1
            acc = correct / hard_total if hard_total else math.nan
            metrics = {"loss": loss_sum / max(1, batches), "train_accuracy": acc, "epochs": epoch, "updates": step}
            if updates is None and acc > target:
                break
        if updates is not None:
            # The labels' own accuracy after the last update, on the judged window and uncropped.
            hard = (yt == 0.0) | (yt == 1.0)
            if bool(hard.any()):
                p = torch.as_tensor(self.member_probs(seg[hard], window)).mean(0)  # (n_hard,)
                metrics["train_accuracy"] = float(((p > 0.5) == (yt[hard].cpu() > 0.5)).float().mean())
        return metrics

    # ----- copies and checkpoints -----

    def clone(self) -> RewardEnsemble:
        """Independent deep copy (weights and optimizer state)."""
        return copy.deepcopy(self)

    def state_dict(self) -> dict[str, Any]:
        """Weights, optimizer state, dims and config: everything :meth:`load` needs."""
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": asdict(self.cfg),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore weights and optimizer state saved by :meth:`state_dict` (dims must agree)."""
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(f"checkpoint dims {state['obs_dim'], state['act_dim']} != model's")
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])

    def save(self, path: str) -> None:
        """Write :meth:`state_dict` to ``path`` with ``torch.save``."""
        torch.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str, device: str = "cpu") -> RewardEnsemble:
        """Rebuild a model saved by :meth:`save` (``weights_only=True``: no pickled code is run)."""
        state = torch.load(path, map_location=device, weights_only=True)
        model = cls(state["obs_dim"], state["act_dim"], RewardConfig(**state["config"]), seed=0, device=device)
        model.load_state_dict(state)
        return model
