"""A fixed, cached pool of segments per env for the reward-learning benchmark.

The pool holds length-H segments from a *spread* of behaviours and *similarity-trap twins*:

- DMC (walker_walk): a short SAC run on the true reward (``Learner``, method ``sac``, cpu preset);
  actor checkpoints along the way (untrained, middle, last), each rolled out with Gaussian action
  noise at several levels, plus uniform-random actions.
- Meta-World (button-press): the scripted policy (``metaworld.policies``), at full and reduced speed,
  with action noise at several levels, plus uniform-random actions, over several goal seeds.
- Trap twins: a segment of a good rollout and a copy that shares its first H-k steps exactly and
  branches for the last k steps (walker: flailing actions that make it fall; button-press: the same
  approach, but the hand hesitates or drifts a few millimetres a step sideways just before the
  press, so it stops short of the button or slides off its edge). The branch replays the
  episode's recorded actions from ``reset(seed)`` (MuJoCo is deterministic), so only the public
  ``Env`` API is used; the shared prefix is copied, hence identical to the bit.

A pool is written once per (env, seed, builder version, config) as an npz under
``~/.cache/preflab/pools/`` (atomic rename) and read back on the next call.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from learner.envs import ENVS, Env, make_env

#: Bump when the pool construction changes; part of the cache key. One per env family, so that a change
#: to one family's pools leaves the other's caches (walker's takes ~45 min to build here) valid.
BUILDER_VERSIONS = {
    "dmc": 1,
    "metaworld": 3,  # 2-3: subtle near misses (slow down / slide off the button) instead of pulling away
}


def builder_version(env_name: str) -> int:
    """The builder version of ``env_name``'s family."""
    return BUILDER_VERSIONS[ENVS[env_name].family]
DEFAULT_CACHE = Path(os.environ.get("PREFLAB_CACHE", Path.home() / ".cache" / "preflab")) / "pools"

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PoolConfig:
    """How a pool is built; every field is part of the cache key."""

    segment_length: int = 50
    """Steps per segment (PEBBLE / STRAPPER H = 50)."""
    episode_steps: int = 250
    """Steps per rollout; walker's 1000-step episodes are cut short, button-press presses by ~60."""
    episodes_per_behaviour: int = 4
    """Rollouts per (checkpoint or policy speed, noise level) and per random-action behaviour."""
    noise_levels: tuple[float, ...] = (0.0, 0.3, 0.8)
    """Std of Gaussian noise added to policy actions (then clipped to [-1, 1])."""
    sac_steps: int = 10_000
    """DMC: env steps of the SAC run on the true reward (cpu preset)."""
    sac_checkpoints: int = 3
    """DMC: actor snapshots, evenly spaced from the first learning step to ``sac_steps``."""
    sac_threads: int = 1
    """DMC: torch threads for the SAC run (the machine is shared)."""
    env_seeds: int = 8
    """Meta-World: goal seeds (button positions); DMC: initial-state seeds cycle through these too."""
    trap_twins: int = 400
    """Similarity-trap twins to build (fewer if too few branch points qualify)."""
    trap_tail: int = 15
    """k: steps at the end of a twin that differ from its original."""
    twins_per_episode: int = 4
    """Twins branched (at different steps, with different tails) from one base rollout."""
    trap_noise: float = 0.1
    """Action noise of the base rollouts of twins (DMC's reset seeds vary them anyway)."""
    trap_require_agreement: bool = True
    """Meta-World: keep a twin only when the pressing original also has the higher dense return."""
    trap_min_gap: float = 1.0
    """DMC: keep a twin only when |return difference| ≥ this (the change must be decisive)."""


class Pool(NamedTuple):
    """Segments ``(N, H, ·)`` with provenance, and the trap twin pairs ``(T, 2)`` (original, twin)."""

    obs: np.ndarray  # (N, H, obs_dim) float32
    actions: np.ndarray  # (N, H, act_dim) float32
    rewards: np.ndarray  # (N, H) float32 true rewards
    successes: np.ndarray  # (N, H) bool (Meta-World; all False on DMC)
    source: np.ndarray  # (N,) int index into source_names
    group: np.ndarray  # (N,) int; a twin shares its original's group (splits keep groups together)
    trap_pairs: np.ndarray  # (T, 2) int segment indices (original, twin)
    source_names: np.ndarray  # (S,) str behaviour names
    meta: dict  # env, seed, config, build time, trap checks

    def __len__(self) -> int:
        return self.obs.shape[0]


# ----- rollouts -----


class _Rollout(NamedTuple):
    obs: np.ndarray  # (T, obs)
    actions: np.ndarray  # (T, act)
    rewards: np.ndarray  # (T,)
    successes: np.ndarray  # (T,)


def rollout(env: Env, policy: Policy, steps: int, seed: int, noise: float, rng: np.random.Generator,
            prefix: np.ndarray | None = None) -> _Rollout:  # fmt: skip
    """``steps`` steps from ``reset(seed)``: first the actions of ``prefix`` (if any), then the policy + noise."""
    o = env.reset(seed=seed)
    obs, act, rew, suc = [], [], [], []
    for t in range(steps):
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
        o = step.obs
    return _Rollout(np.asarray(obs, np.float32), np.asarray(act, np.float32),
                    np.asarray(rew, np.float32), np.asarray(suc, bool))  # fmt: skip


def _random_policy(act_dim: int, rng: np.random.Generator) -> Policy:
    return lambda o: rng.uniform(-1.0, 1.0, act_dim)


def _sac_policies(env_name: str, seed: int, cfg: PoolConfig, progress) -> list[tuple[str, Policy]]:
    """Actor snapshots of a short SAC run on the true reward, as deterministic policies."""
    import torch

    from learner.config import preset
    from learner.loop import Learner
    from learner.sac import Actor

    base = preset("cpu", env_name)
    run = replace(base, loop=replace(base.loop, method="sac", seed=seed, steps=cfg.sac_steps,
                                     threads=cfg.sac_threads))  # fmt: skip
    learner = Learner(run)
    first = run.loop.seed_steps
    marks = np.linspace(first, cfg.sac_steps, cfg.sac_checkpoints).astype(int)
    out = []
    for mark in marks:
        learner.run(int(mark), progress=progress)
        actor = Actor(learner.env.obs_dim, learner.env.act_dim, run.sac)
        actor.load_state_dict(copy.deepcopy(learner.agent.actor.state_dict()))
        actor.eval()

        def act(o: np.ndarray, actor=actor) -> np.ndarray:
            with torch.no_grad():
                a, _ = actor(torch.as_tensor(o, dtype=torch.float32)[None], deterministic=True)
            return a[0].numpy()

        out.append((f"sac@{mark}", act))
    return out


def _scripted_policies(env_name: str) -> list[tuple[str, Policy]]:
    """Meta-World's scripted policy at full speed and at 30 % (slow, often short of the button)."""
    import warnings

    from metaworld.policies import ENV_POLICY_MAP

    pol = ENV_POLICY_MAP[ENVS[env_name].task]()

    def full(o: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips anyway
            return np.clip(pol.get_action(o), -1, 1)

    return [("scripted", full), ("scripted_slow", lambda o: 0.3 * full(o))]


# ----- trap twins -----


def _dmc_tail(rng: np.random.Generator, act_dim: int) -> Policy:
    # Flailing: saturated random actions, redrawn every step (the walker stumbles and falls).
    return lambda o: rng.choice([-1.0, 1.0], size=act_dim)


def _metaworld_tail(rng: np.random.Generator, base: Policy) -> Policy:
    # Near miss, the same approach to the end: the hand either slows down (moves at 40-85 % of the
    # policy's speed, so the press would come a few steps after the segment ends) or drifts sideways
    # across the button face (0.15-0.4 of an action unit a step, so it slides off the button's edge).
    if rng.random() < 0.5:
        scale = rng.uniform(0.4, 0.85)

        def act(o: np.ndarray) -> np.ndarray:
            a = np.asarray(base(o), np.float64).copy()
            a[:3] *= scale
            return a

        return act
    drift = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.4))

    def slide(o: np.ndarray) -> np.ndarray:
        a = np.asarray(base(o), np.float64).copy()
        a[0] = np.clip(a[0] + drift, -1.0, 1.0)
        return a

    return slide


def _twin(env: Env, ep: _Rollout, ep_seed: int, start: int, cfg: PoolConfig, tail: Policy) -> _Rollout:
    """Branch of ``ep`` at ``start + H - k``: the same prefix (copied), a new k-step tail."""
    h, k = cfg.segment_length, cfg.trap_tail
    branch = start + h - k
    new = rollout(env, tail, branch + k, ep_seed, 0.0, np.random.default_rng(0), prefix=ep.actions[:branch])
    if not np.array_equal(new.obs[:branch + 1], ep.obs[:branch + 1]):
        raise RuntimeError("replaying recorded actions did not reproduce the episode (non-deterministic env)")
    seg = slice(start, start + h)
    return _Rollout(*(np.concatenate([a[seg][: h - k], b[branch:]]) for a, b in zip(ep, new, strict=True)))


# ----- the builder -----


def build_pool(env_name: str, seed: int = 0, cfg: PoolConfig = PoolConfig(), progress=None) -> Pool:
    """Roll out every behaviour, cut segments, build trap twins (see the module docstring)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    info = ENVS[env_name]
    metaworld = info.family == "metaworld"
    h, k = cfg.segment_length, cfg.trap_tail
    tick = progress or (lambda n: None)
    env_seeds = [seed * 1000 + i for i in range(cfg.env_seeds if metaworld else 1)]
    envs = {s: make_env(env_name, seed=s) for s in env_seeds}  # Meta-World: one button position each
    any_env = envs[env_seeds[0]]
    policies = _scripted_policies(env_name) if metaworld else _sac_policies(env_name, seed, cfg, tick)
    behaviours: list[tuple[str, Policy, float]] = [
        (f"{name}+noise{noise:g}", pol, noise) for name, pol in policies for noise in cfg.noise_levels
    ]
    behaviours.append(("random", _random_policy(any_env.act_dim, rng), 0.0))

    segs: list[_Rollout] = []
    source: list[int] = []
    group: list[int] = []  # the episode a segment comes from: splits keep episodes whole
    n_eps = 0
    for b, (_, pol, noise) in enumerate(behaviours):
        for e in range(cfg.episodes_per_behaviour):
            env = envs[env_seeds[e % len(env_seeds)]]
            ep_seed = int(rng.integers(2**31))
            ep = rollout(env, pol, cfg.episode_steps, ep_seed, noise, rng)
            tick(cfg.episode_steps)
            n_eps += 1
            offset = int(rng.integers(0, h)) if cfg.episode_steps >= 2 * h else 0  # windows at a random phase
            for start in range(offset, cfg.episode_steps - h + 1, h):
                segs.append(_Rollout(*(a[start : start + h] for a in ep)))
                source.append(b)
                group.append(n_eps)

    # Twins branch from the best behaviour's noise-free rollouts: the last SAC actor / the scripted policy.
    best_name = policies[0][0] if metaworld else policies[-1][0]
    best = next(i for i, (n, _, z) in enumerate(behaviours) if n.startswith(best_name + "+") and z == 0.0)
    best_pol = policies[0][1] if metaworld else policies[-1][1]
    twin_source = len(behaviours)
    trap_pairs: list[tuple[int, int]] = []
    checks = {"candidates": 0, "success_differs": 0, "return_agrees_with_success": 0}
    gaps: list[float] = []
    hand_gaps: list[float] = []
    tries, made_here = 0, cfg.twins_per_episode
    while len(trap_pairs) < cfg.trap_twins and tries < 20 * cfg.trap_twins:
        tries += 1
        if made_here >= cfg.twins_per_episode:  # a fresh base episode of the best behaviour
            env = envs[env_seeds[int(rng.integers(len(env_seeds)))]]
            ep_seed = int(rng.integers(2**31))
            ep = rollout(env, best_pol, cfg.episode_steps, ep_seed, cfg.trap_noise, rng)
            tick(cfg.episode_steps)
            n_eps, made_here = n_eps + 1, 0
        made_here += 1  # every try counts, so a base episode with no usable branch point is left soon
        if metaworld:
            hits = np.flatnonzero(ep.successes)
            if not len(hits):
                continue
            # The press lands inside the tail: the branch point comes 1..k-1 steps before it.
            start = int(hits[0]) - (h - k) - int(rng.integers(1, k))
            if start < 0:
                continue
            tail = _metaworld_tail(rng, policies[0][1])
        else:
            start = int(rng.integers(0, cfg.episode_steps - h + 1))
            tail = _dmc_tail(rng, env.act_dim)
        twin = _twin(env, ep, ep_seed, start, cfg, tail)
        orig = _Rollout(*(a[start : start + h] for a in ep))
        checks["candidates"] += 1
        gap = float(orig.rewards.sum() - twin.rewards.sum())
        if metaworld:
            if not (orig.successes.any() and not twin.successes.any()):
                continue
            checks["success_differs"] += 1
            checks["return_agrees_with_success"] += int(gap > 0)
            if cfg.trap_require_agreement and gap <= 0:
                continue
        elif abs(gap) < cfg.trap_min_gap:
            continue
        gaps.append(gap)
        if metaworld:  # how near the miss is: hand positions (obs[:3], metres) at the last step
            hand_gaps.append(float(np.linalg.norm(orig.obs[-1, :3] - twin.obs[-1, :3])))
        g = len(segs)
        segs += [orig, twin]
        source += [best, twin_source]
        group += [n_eps, n_eps]
        trap_pairs.append((g, g + 1))
        tick(h)
    for e in envs.values():
        e.close()

    stack = lambda i: np.stack([s[i] for s in segs])  # noqa: E731
    gaps_a = np.asarray(gaps)
    meta = {
        "env": env_name, "seed": seed, "builder_version": builder_version(env_name), "config": asdict(cfg),
        "build_s": time.perf_counter() - t0, "segments": len(segs), "trap_twins": len(trap_pairs),
        "trap_checks": {**checks, "return_gap_mean": float(gaps_a.mean()) if len(gaps) else None,
                        "return_gap_abs_median": float(np.median(np.abs(gaps_a))) if len(gaps) else None,
                        "original_wins_by_return": float((gaps_a > 0).mean()) if len(gaps) else None,
                        "final_hand_gap_cm_median": 100 * float(np.median(hand_gaps)) if hand_gaps else None},
        "behaviour_returns": {},
    }  # fmt: skip
    names = [n for n, _, _ in behaviours] + ["trap_twin"]
    src = np.asarray(source)
    rets = stack(2).sum(1)
    meta["behaviour_returns"] = {names[b]: float(rets[src == b].mean()) for b in np.unique(src)}
    return Pool(stack(0), stack(1), stack(2), stack(3), src, np.asarray(group),
                np.asarray(trap_pairs, np.int64).reshape(-1, 2), np.asarray(names), meta)  # fmt: skip


def default_config(env_name: str) -> PoolConfig:
    """The pool config used for ``env_name``: Meta-World rolls out more, shorter-lived scripted episodes."""
    if ENVS[env_name].family == "metaworld":
        return PoolConfig(episodes_per_behaviour=12, trap_twins=200)
    return PoolConfig()


# ----- the cache -----


def cache_path(env_name: str, seed: int, cfg: PoolConfig, cache_dir: str | Path | None = None) -> Path:
    """``<cache>/<env>-seed<seed>-v<version>-<hash of cfg>.npz``."""
    digest = hashlib.sha1(json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:10]
    return Path(cache_dir or DEFAULT_CACHE) / f"{env_name}-seed{seed}-v{builder_version(env_name)}-{digest}.npz"


def save_pool(pool: Pool, path: str | Path) -> None:
    """Write ``pool`` as npz, atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    arrays = {f: getattr(pool, f) for f in Pool._fields if f != "meta"}
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays, meta=np.asarray(json.dumps(pool.meta)))
    os.replace(tmp, path)


def load_pool(path: str | Path) -> Pool:
    """Read a pool written by :func:`save_pool`."""
    with np.load(path, allow_pickle=False) as z:
        fields = {f: z[f] for f in Pool._fields if f != "meta"}
        meta = json.loads(str(z["meta"]))
    return Pool(**fields, meta=meta)


def get_pool(env_name: str, seed: int = 0, cfg: PoolConfig = PoolConfig(),
             cache_dir: str | Path | None = None, progress=None) -> tuple[Pool, bool]:  # fmt: skip
    """The cached pool, built and saved first when missing; returns ``(pool, cache_hit)``."""
    path = cache_path(env_name, seed, cfg, cache_dir)
    if path.exists():
        return load_pool(path), True
    pool = build_pool(env_name, seed, cfg, progress)
    save_pool(pool, path)
    return pool, False
