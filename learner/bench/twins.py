"""Similarity-trap twins: a segment and a copy that shares all but the last k steps of its labeled window.

The twin replays the base episode's recorded actions from ``reset(seed)`` (MuJoCo is deterministic,
and only the public ``Env`` API is used) up to the branch point ``start + margin + H - k``, then
follows a tail policy for the last k labeled steps and the right margin. The shared prefix is copied
from the base episode, hence identical to the bit.

- walker (DMC): the tail flails (saturated random actions): the walker stumbles.
- Meta-World: a near miss of the same approach: the hand slows to 40-85 % of the policy's speed (the
  press would come after the window) or drifts sideways across the button face and slides off it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from learner.envs import Env

Policy = Callable[[np.ndarray], np.ndarray]


class Rollout(NamedTuple):
    """Per-step arrays of one rollout or segment."""

    obs: np.ndarray  # (T, obs)
    actions: np.ndarray  # (T, act)
    rewards: np.ndarray  # (T,)
    successes: np.ndarray  # (T,)

    def cut(self, start: int, length: int) -> Rollout:
        """Steps ``[start, start + length)``."""
        return Rollout(*(a[start : start + length] for a in self))


def rollout(env: Env, policy: Policy, steps: int, seed: int, noise: float, rng: np.random.Generator,
            prefix: np.ndarray | None = None, after_success: int | None = None) -> Rollout:  # fmt: skip
    """``steps`` steps from ``reset(seed)``: first the actions of ``prefix`` (if any), then the policy + noise.

    ``after_success``: stop that many steps after the first success (a twin's base episode needs no more).
    """
    o = env.reset(seed=seed)
    obs, act, rew, suc = [], [], [], []
    first_success = None
    for t in range(steps):
        if first_success is not None and after_success is not None and t >= first_success + after_success:
            break
        if prefix is not None and t < len(prefix):
            a = prefix[t]
        else:
            a = np.asarray(policy(o), np.float64)
            if noise:
                a = a + noise * rng.standard_normal(a.shape)
            a = np.clip(a, -1.0, 1.0).astype(np.float32)  # stored as float32, so replays step the same
        step = env.step(a)
        obs.append(o)
        act.append(a)
        rew.append(step.reward)
        suc.append(step.success)
        if step.success and first_success is None:
            first_success = t
        o = step.obs
    return Rollout(np.asarray(obs, np.float32), np.asarray(act, np.float32),
                   np.asarray(rew, np.float32), np.asarray(suc, bool))  # fmt: skip


def dmc_tail(rng: np.random.Generator, act_dim: int) -> Policy:
    """Flailing: saturated random actions, redrawn every step."""
    return lambda o: rng.choice([-1.0, 1.0], size=act_dim)


def metaworld_tail(rng: np.random.Generator, base: Policy) -> Policy:
    """A near miss of ``base``: slower (×0.4-0.85), or drifting sideways 0.15-0.4 action units a step."""
    if rng.random() < 0.5:
        scale = rng.uniform(0.4, 0.85)

        def slow(o: np.ndarray) -> np.ndarray:
            a = np.asarray(base(o), np.float64).copy()
            a[:3] *= scale
            return a

        return slow
    drift = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.4))

    def slide(o: np.ndarray) -> np.ndarray:
        a = np.asarray(base(o), np.float64).copy()
        a[0] = np.clip(a[0] + drift, -1.0, 1.0)
        return a

    return slide


def branch(env: Env, ep: Rollout, ep_seed: int, start: int, seg_len: int, at: int, tail: Policy) -> Rollout:
    """The twin of segment ``ep[start : start + seg_len]`` that follows ``tail`` from step ``start + at`` on."""
    b = start + at
    new = rollout(env, tail, start + seg_len, ep_seed, 0.0, np.random.default_rng(0), prefix=ep.actions[:b])
    if not np.array_equal(new.obs[: b + 1], ep.obs[: b + 1]):
        raise RuntimeError("replaying recorded actions did not reproduce the episode (non-deterministic env)")
    return Rollout(*(np.concatenate([a[start:b], c[b : start + seg_len]]) for a, c in zip(ep, new, strict=True)))


def dmc_start(ep: Rollout, seg_len: int, margin: int, h: int, rng: np.random.Generator) -> int:
    """A segment start whose labeled window does better than the episode's median window (the walker is up
    and moving there, so a stumble costs it): a twin of a window where nothing goes on is no trap."""
    win = np.convolve(ep.rewards, np.ones(h), "valid")[margin : len(ep.rewards) - seg_len + margin + 1]  # by start
    good = np.flatnonzero(win >= np.median(win))
    return int(rng.choice(good))


def metaworld_start(ep: Rollout, margin: int, h: int, k: int, rng: np.random.Generator) -> int | None:
    """A segment start whose labeled window's last k steps hold the episode's first success, or None."""
    hits = np.flatnonzero(ep.successes)
    if not len(hits):
        return None
    # The press lands 1..k-1 steps after the branch point (start + margin + H - k).
    start = int(hits[0]) - (margin + h - k) - int(rng.integers(1, k))
    return start if start >= 0 and start + h + 2 * margin <= len(ep.obs) else None
