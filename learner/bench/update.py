"""SAC update cost: PrefLab's agent vs Stable-Baselines3's SAC at the same sizes, in one process.

Both take the same random minibatches; SB3 (an optional, benchmark-only dependency) is timed through
its own ``train(gradient_steps)``, which samples from its own replay buffer as it does in real use.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from learner.config import SACConfig
from learner.replay import Batch
from learner.sac import SAC

#: (hidden_dim, hidden_depth, batch_size): cpu preset, paper Meta-World, paper DMC.
SIZES = ((256, 2, 256), (256, 3, 512), (1024, 2, 1024))


def _ours_ms(obs_dim: int, act_dim: int, size: tuple[int, int, int], iters: int, rng) -> float:
    h, d, b = size
    agent = SAC(obs_dim, act_dim, SACConfig(hidden_dim=h, hidden_depth=d, batch_size=b), seed=0)
    batch = Batch(
        rng.standard_normal((b, obs_dim), dtype=np.float32), rng.uniform(-1, 1, (b, act_dim)).astype(np.float32),
        rng.standard_normal((b, 1), dtype=np.float32), rng.standard_normal((b, obs_dim), dtype=np.float32),
        np.ones((b, 1), np.float32),
    )
    for _ in range(3):
        agent.update(batch)
    t0 = time.perf_counter()
    for _ in range(iters):
        agent.update(batch)
    return (time.perf_counter() - t0) / iters * 1000


def _sb3_ms(obs_dim: int, act_dim: int, size: tuple[int, int, int], iters: int, rng) -> float | None:
    try:
        import gymnasium as gym
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    h, d, b = size

    class _Dummy(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

    model = SB3SAC("MlpPolicy", _Dummy(), batch_size=b, buffer_size=10_000, learning_starts=0, tau=0.005,
                   gamma=0.99, ent_coef="auto_0.1", target_update_interval=2, device="cpu",
                   policy_kwargs={"net_arch": [h] * d}, seed=0)
    buf = model.replay_buffer
    for _ in range(2 * b):
        buf.add(rng.standard_normal((1, obs_dim)), rng.standard_normal((1, obs_dim)),
                rng.uniform(-1, 1, (1, act_dim)), rng.standard_normal(1), np.zeros(1), [{}])
    model._setup_learn(total_timesteps=1)
    model.train(gradient_steps=3, batch_size=b)
    t0 = time.perf_counter()
    model.train(gradient_steps=iters, batch_size=b)
    return (time.perf_counter() - t0) / iters * 1000


def bench_update(obs_dim: int = 24, act_dim: int = 6, threads: int = 0, rounds: int = 3,
                 sizes=SIZES) -> list[dict]:
    """Median ms per update of ours and SB3's over ``rounds`` interleaved rounds, per size."""
    if threads:
        torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    rows = []
    for size in sizes:
        iters = max(3, int(3000 / (size[0] * size[2] / 256)))  # about the same seconds per size
        iters = min(iters, 200)
        ours, sb3 = [], []
        for _ in range(rounds):  # interleaved, so a busy moment hits both
            ours.append(_ours_ms(obs_dim, act_dim, size, iters, rng))
            s = _sb3_ms(obs_dim, act_dim, size, iters, rng)
            if s is not None:
                sb3.append(s)
        o = float(np.median(ours))
        s_med = float(np.median(sb3)) if sb3 else None
        rows.append({"hidden_dim": size[0], "hidden_depth": size[1], "batch_size": size[2],
                     "ours_ms": o, "sb3_ms": s_med, "sb3_over_ours": (s_med / o) if s_med else None,
                     "threads": torch.get_num_threads()})
    return rows
