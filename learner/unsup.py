"""PEBBLE's unsupervised pre-training reward: k-NN particle estimate of state entropy."""

from __future__ import annotations

import numpy as np
import torch


class RunningStd:
    """Running mean/variance (Chan et al. parallel update), to normalise the intrinsic reward's scale."""

    def __init__(self, eps: float = 1e-4):
        self.mean, self.var, self.count = 0.0, 1.0, eps

    def update(self, x: np.ndarray) -> None:
        """Fold a batch of values into the statistics."""
        b_mean, b_var, b_count = float(np.mean(x)), float(np.var(x)), x.size
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean += delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var, self.count = m2 / total, total

    @property
    def std(self) -> float:
        """Standard deviation of everything seen so far."""
        return float(np.sqrt(self.var))


def knn_distance(x: torch.Tensor, pool: torch.Tensor, k: int, chunk: int = 8192) -> torch.Tensor:
    """Distance from each row of x (B, D) to its k-th nearest row of pool (N, D), chunked over N.

    A point of ``x`` that is also in ``pool`` finds itself at distance 0, so with k=5 this is
    PEBBLE's "k+1-th neighbour including itself" convention.
    """
    best = None  # (B, k) smallest distances so far
    for lo in range(0, pool.shape[0], chunk):
        d = torch.cdist(x, pool[lo : lo + chunk])  # (B, chunk)
        cand = d if best is None else torch.cat([best, d], dim=1)
        best = cand.topk(min(k + 1, cand.shape[1]), dim=1, largest=False).values
    assert best is not None, "empty pool"
    return best[:, min(k, best.shape[1] - 1)]


class StateEntropyReward:
    """r_int(s) = k-NN distance of s within the buffer's states, divided by its running std (PEBBLE)."""

    def __init__(self, k: int = 5):
        self.k = k
        self.stats = RunningStd()

    def __call__(self, obs: np.ndarray, buffer_obs: np.ndarray) -> np.ndarray:
        """Intrinsic rewards (B, 1) for a batch ``obs`` (B, D) against the states in ``buffer_obs``."""
        with torch.no_grad():
            dist = knn_distance(torch.as_tensor(obs), torch.as_tensor(buffer_obs), self.k).numpy()
        self.stats.update(dist)
        return (dist / max(self.stats.std, 1e-8)).astype(np.float32)[:, None]
