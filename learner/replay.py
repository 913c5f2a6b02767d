"""Preallocated replay buffer holding transitions, both rewards and the physics state of every step."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from learner.types import PairBatch, SegmentBatch


class Batch(NamedTuple):
    """A minibatch of transitions for SAC."""

    obs: np.ndarray  # (B, obs_dim)
    actions: np.ndarray  # (B, act_dim)
    rewards: np.ndarray  # (B, 1) learned reward
    next_obs: np.ndarray  # (B, obs_dim)
    not_dones: np.ndarray  # (B, 1) 0 only at true terminal states (time limits bootstrap)


class ReplayBuffer:
    """A ring buffer of fixed capacity; every array is allocated once, up front."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, state_dim: int = 0):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)  # learned (or intrinsic) reward, relabeled
        self.true_rewards = np.zeros(capacity, np.float32)
        self.not_dones = np.ones(capacity, np.float32)
        self.successes = np.zeros(capacity, bool)
        self.states = np.zeros((capacity, state_dim), np.float64)
        # Which episode a slot belongs to and a global step count: a segment is valid only where both
        # say its H slots are consecutive steps of one episode (also across the ring's wrap point).
        self.episodes = np.full(capacity, -1, np.int64)
        self.steps = np.full(capacity, -1, np.int64)
        self.ptr = 0
        self.size = 0
        self.total = 0  # transitions ever added

    @staticmethod
    def nbytes_for(capacity: int, obs_dim: int, act_dim: int, state_dim: int) -> int:
        """Bytes the buffer will allocate, for the memory budget check before a run starts."""
        per_step = 4 * (2 * obs_dim + act_dim + 3) + 1 + 8 * state_dim + 16
        return capacity * per_step

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays."""
        return sum(a.nbytes for a in vars(self).values() if isinstance(a, np.ndarray))

    def add(self, obs, action, reward, true_reward, next_obs, terminated, success, state, episode) -> None:
        """Store one transition; ``state`` is the physics state in which ``obs`` was observed."""
        i = self.ptr
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.true_rewards[i] = true_reward
        self.next_obs[i] = next_obs
        self.not_dones[i] = 0.0 if terminated else 1.0
        self.successes[i] = success
        if self.states.shape[1]:
            self.states[i] = state
        self.episodes[i] = episode
        self.steps[i] = self.total
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.total += 1

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniform minibatch of transitions."""
        idx = rng.integers(0, self.size, size=batch_size)
        return Batch(
            self.obs[idx], self.actions[idx], self.rewards[idx, None], self.next_obs[idx],
            self.not_dones[idx, None],
        )

    def _valid_starts(self, starts: np.ndarray, length: int) -> np.ndarray:
        last = (starts + length - 1) % self.capacity
        return (
            (self.episodes[starts] >= 0)
            & (self.episodes[starts] == self.episodes[last])
            & (self.steps[last] - self.steps[starts] == length - 1)
        )

    def segment_starts(self, n: int, length: int, rng: np.random.Generator, recent_episodes: int = 0) -> np.ndarray:
        """``n`` random start slots of whole length-``length`` segments inside single episodes.

        ``recent_episodes`` > 0 draws only from the newest that many episodes (B-Pref keeps its last
        100 trajectories for queries).
        """
        if self.size < length:
            raise ValueError(f"buffer holds {self.size} steps, fewer than one segment of {length}")
        span = self.size
        if recent_episodes > 0:
            newest = self.episodes[(self.ptr - 1) % self.capacity]
            # Episodes are written in order, so the recent ones are the newest `span` slots.
            span = int(np.count_nonzero(self.episodes[: self.size] > newest - recent_episodes))
        out = np.empty(0, np.int64)
        for _ in range(100):  # rejection sampling; almost every start is valid once episodes are long
            back = rng.integers(1, span + 1, size=2 * (n - len(out)) + 8)
            cand = (self.ptr - back) % self.capacity if span < self.size else back - 1
            out = np.concatenate([out, cand[self._valid_starts(cand, length)]])[:n]
            if len(out) == n:
                return out
        raise ValueError(f"could not find {n} valid segments of length {length} in the buffer")

    def segments(self, starts: np.ndarray, length: int) -> SegmentBatch:
        """The segments beginning at ``starts``, with physics states for rendering."""
        idx = (starts[:, None] + np.arange(length)[None, :]) % self.capacity  # (N, H)
        return SegmentBatch(
            obs=self.obs[idx], actions=self.actions[idx], true_rewards=self.true_rewards[idx],
            starts=starts.astype(np.int64), states=self.states[idx], successes=self.successes[idx],
        )

    def sample_pairs(self, n: int, length: int, rng: np.random.Generator, recent_episodes: int = 0) -> PairBatch:
        """``n`` pairs of independently drawn segments (from the newest ``recent_episodes`` if > 0)."""
        return PairBatch(
            self.segments(self.segment_starts(n, length, rng, recent_episodes), length),
            self.segments(self.segment_starts(n, length, rng, recent_episodes), length),
        )

    def relabel(self, reward_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], batch_size: int = 16384):
        """Replace every stored learned reward by ``reward_fn(obs, actions)``, in batches."""
        for lo in range(0, self.size, batch_size):
            hi = min(lo + batch_size, self.size)
            self.rewards[lo:hi] = reward_fn(self.obs[lo:hi], self.actions[lo:hi])

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Everything needed to restore the buffer (filled part only)."""
        arrays = {k: v[: self.size] for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        return {**arrays, "ptr": self.ptr, "size": self.size, "total": self.total}

    def load_state_dict(self, sd: dict) -> None:
        """Restore from ``state_dict()`` into this (same-shaped) buffer."""
        size = int(sd["size"])
        for k, v in vars(self).items():
            if isinstance(v, np.ndarray):
                v[:size] = sd[k]
        self.ptr, self.size, self.total = int(sd["ptr"]), size, int(sd["total"])
