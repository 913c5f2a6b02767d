"""Deterministic evaluation as B-Pref does it: the policy's mean action, the true reward, fixed env seeds.

B-Pref (``train_PEBBLE.py``, ``evaluate``) runs ``num_eval_episodes=10`` episodes every
``eval_frequency=10000`` steps with ``agent.act(obs, sample=False)`` and counts an episode a success when
Meta-World's flag was set at any step. Unlike B-Pref, which plays them on the training env, the episodes
here run on a private env, so the training env's episode, the replay buffer and every RNG stream the
training draws from are left as they were.

Deviation: B-Pref lets Meta-World draw a new goal at every reset (``_freeze_rand_vec = False``); here, as in
training (``learner.envs``), the goal is fixed by the run seed and resets ignore their seed, so the mean
action's episodes are all the same episode: it is played once (``episodes`` says 1) instead of ten times.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from learner.envs import ENVS, make_env

#: Evaluation episode i of run seed s resets its env with seed ``EVAL_SEED_BASE + EVAL_SEED_STRIDE·s + i``:
#: far from the run seeds the training env is seeded with, the same at every evaluation and for every
#: method of that run seed, and disjoint between run seeds while episodes ≤ the stride.
EVAL_SEED_BASE = 10_000
EVAL_SEED_STRIDE = 100


def eval_seeds(run_seed: int, episodes: int) -> list[int]:
    """Env reset seeds of the ``episodes`` evaluation episodes of run ``run_seed``."""
    if not 0 < episodes <= EVAL_SEED_STRIDE:
        raise ValueError(f"eval_episodes must be in 1..{EVAL_SEED_STRIDE}, got {episodes}")
    if run_seed < 0:
        raise ValueError(f"run seeds are non-negative, got {run_seed}")
    start = EVAL_SEED_BASE + EVAL_SEED_STRIDE * run_seed
    return list(range(start, start + episodes))


class Evaluator:
    """A private copy of the run's env that plays the evaluation episodes."""

    def __init__(self, env_name: str, run_seed: int, episodes: int):
        # Built with the run seed: Meta-World fixes its goal at construction (as the training env's);
        # dm_control's initial states come from the reset seeds alone.
        self.env = make_env(env_name, seed=run_seed)
        self.metaworld = ENVS[env_name].family == "metaworld"
        # Meta-World: one goal, resets that ignore the seed, a deterministic policy: one distinct episode.
        self.seeds = eval_seeds(run_seed, episodes)[: 1 if self.metaworld else episodes]

    def run(self, act: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
        """Play one episode per seed with ``act`` (obs -> action); mean and std of the true return, the
        episodes, and for Meta-World the fraction that succeeded at any step."""
        returns, successes = [], []
        for seed in self.seeds:
            obs = self.env.reset(seed=seed)
            total, success, done = 0.0, False, False
            while not done:
                res = self.env.step(act(obs))
                total += res.reward
                success |= res.success
                obs = res.obs
                done = res.terminated or res.truncated
            returns.append(total)
            successes.append(float(success))
        out = {"return": float(np.mean(returns)), "return_std": float(np.std(returns)),
               "episodes": len(returns)}  # fmt: skip
        if self.metaworld:
            out["success"] = float(np.mean(successes))
        return out
