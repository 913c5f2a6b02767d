"""Synthetic segment pairs for learner tests: random states, true reward linear in the state."""

from __future__ import annotations

import numpy as np

from learner.types import PairBatch, SegmentBatch


def linear_weights(obs_dim: int, seed: int = 0) -> np.ndarray:
    """Fixed unit-norm weights ``w`` of the true reward ``r(s, a) = w · s``."""
    w = np.random.default_rng(seed).standard_normal(obs_dim)
    return (w / np.linalg.norm(w)).astype(np.float32)


def make_segments(
    n: int, h: int, obs_dim: int, act_dim: int, rng: np.random.Generator, w: np.ndarray | None = None
) -> SegmentBatch:
    """N segments of H steps; ``true_rewards = obs @ w`` (w from :func:`linear_weights` by default)."""
    w = linear_weights(obs_dim) if w is None else w
    obs = rng.standard_normal((n, h, obs_dim)).astype(np.float32)  # (N, H, obs)
    act = rng.uniform(-1, 1, (n, h, act_dim)).astype(np.float32)  # (N, H, act)
    rew = (obs @ w).astype(np.float32)  # (N, H)
    return SegmentBatch(obs, act, rew, np.arange(n, dtype=np.int64) * h)


def make_pairs(
    n: int, h: int = 10, obs_dim: int = 4, act_dim: int = 2, seed: int = 0, w: np.ndarray | None = None
) -> PairBatch:
    """N independent (left, right) pairs of synthetic segments."""
    rng = np.random.default_rng(seed)
    return PairBatch(make_segments(n, h, obs_dim, act_dim, rng, w), make_segments(n, h, obs_dim, act_dim, rng, w))


def pairs_with_returns(ret_left: np.ndarray, ret_right: np.ndarray, h: int = 5) -> PairBatch:
    """Pairs whose true rewards are spread evenly so each segment sums to the given return."""
    n = len(ret_left)

    def seg(ret: np.ndarray) -> SegmentBatch:
        rew = np.repeat(np.asarray(ret, np.float32)[:, None] / h, h, axis=1)  # (N, H)
        return SegmentBatch(
            np.zeros((n, h, 1), np.float32), np.zeros((n, h, 1), np.float32), rew, np.zeros(n, np.int64)
        )

    return PairBatch(seg(ret_left), seg(ret_right))


def oracle_labels(pairs: PairBatch) -> np.ndarray:
    """1.0 where the left segment's true return is higher, else 0.0."""
    return (pairs.left.true_rewards.sum(1) > pairs.right.true_rewards.sum(1)).astype(np.float32)
