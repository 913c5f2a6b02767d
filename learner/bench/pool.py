"""A fixed, cached pool of segments per env for the reward-learning benchmark.

Segments are sampled SURF's way: ``H + 2·margin`` steps, of which the centre ``H`` is what a label
is about (the benchmark's oracle reads only that window; crops may use the margins). The pool holds
segments from a *spread* of behaviours and *similarity-trap twins* (``learner/bench/twins.py``):

- DMC (walker_walk): a short SAC run on the true reward (``Learner``, method ``sac``, cpu preset);
  actor checkpoints along the way (untrained, middle, last), each rolled out with Gaussian action
  noise at several levels, plus uniform-random actions. ``group`` is the episode.
- Meta-World (button-press): the scripted policy (``metaworld.policies``), at full and reduced speed,
  with action noise at several levels, plus uniform-random actions, over several goal seeds (button
  positions). ``group`` is the goal seed, so a split by group is a split by goal.

A pool is written once per (env, seed, builder version, config) as an npz under
``~/.cache/preflab/pools/`` (atomic rename) and read back on the next call.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from learner.bench.twins import (
    Policy,
    Rollout,
    branch,
    dmc_start,
    dmc_tail,
    metaworld_start,
    metaworld_tail,
    rollout,
)
from learner.envs import ENVS, make_env

#: Bump when the pool construction changes; part of the cache key. One per env family, so that a change
#: to one family's pools leaves the other's caches valid.
BUILDER_VERSIONS = {
    "dmc": 3,  # 2: H + 2·margin segments, twins branch inside the labeled window; 3: from windows above the median
    "metaworld": 5,  # 4: the same, groups are goal seeds, twins balanced over goal seeds; 5: 4 twins an episode
}


#: Base episodes in a row without a twin after which a goal seed gets no more (it stays in the pool's segments).
BARREN_EPISODES = 25


def builder_version(env_name: str) -> int:
    """The builder version of ``env_name``'s family."""
    return BUILDER_VERSIONS[ENVS[env_name].family]
DEFAULT_CACHE = Path(os.environ.get("PREFLAB_CACHE", Path.home() / ".cache" / "preflab")) / "pools"

@dataclass(frozen=True)
class PoolConfig:
    """How a pool is built; every field is part of the cache key."""

    segment_length: int = 50
    """H: steps a label is about (PEBBLE / STRAPPER H = 50)."""
    margin: int = 5
    """Steps sampled on each side of the labeled window (SURF ``dataaug_window``); segments are H + 2·margin."""
    episode_steps: int = 250
    """Steps per rollout; walker's 1000-step episodes are cut short, button-press presses by ~60."""
    episodes_per_behaviour: int = 6
    """Rollouts per (checkpoint or policy speed, noise level) and per random-action behaviour."""
    noise_levels: tuple[float, ...] = (0.0, 0.3, 0.8)
    """Std of Gaussian noise added to policy actions (then clipped to [-1, 1])."""
    sac_steps: int = 30_000
    """DMC: env steps of the SAC run on the true reward (cpu preset); walker walks by then (0.5 reward a
    step at 30k, 0.03 at 10k: a pool without a walking behaviour has no meaningful twins)."""
    sac_checkpoints: int = 3
    """DMC: actor snapshots, evenly spaced from the first learning step to ``sac_steps``."""
    sac_threads: int = 2
    """DMC: torch threads for the SAC run (it runs before any fit, alone)."""
    policy_seed: int = 0
    """DMC: seed of the SAC run whose snapshots are the behaviours. The validation pool (pool seed 1)
    keeps 0: the same behaviours, other episodes, so it is drawn from the test pool's distribution."""
    env_seeds: int = 10
    """Meta-World: goal seeds (button positions), the split's groups; DMC: initial-state seeds cycle too."""
    trap_twins: int = 1200
    """Similarity-trap twins to build (fewer if too few branch points qualify); ~20 % end up held out."""
    trap_tail: int = 15
    """k: labeled steps at the end of a twin's window that differ from its original."""
    twins_per_episode: int = 4
    """Twins branched (at different steps, with different tails) from one base rollout."""
    trap_noise: float = 0.1
    """Action noise of the base rollouts of twins (DMC's reset seeds vary them anyway)."""
    trap_require_agreement: bool = True
    """Meta-World: keep a twin only when the pressing original also has the higher dense return."""
    trap_min_gap: float = 1.0
    """DMC: keep a twin only when |return difference| ≥ this (the change must be decisive)."""

    @property
    def seg_len(self) -> int:
        """Stored steps per segment, H + 2·margin."""
        return self.segment_length + 2 * self.margin


class Pool(NamedTuple):
    """Segments ``(N, S, ·)``, S = H + 2·margin, with provenance, and trap twin pairs ``(T, 2)`` (original, twin)."""

    obs: np.ndarray  # (N, S, obs_dim) float32
    actions: np.ndarray  # (N, S, act_dim) float32
    rewards: np.ndarray  # (N, S) float32 true rewards
    successes: np.ndarray  # (N, S) bool (Meta-World; all False on DMC)
    source: np.ndarray  # (N,) int index into source_names
    group: np.ndarray  # (N,) int: episode (DMC) or goal seed (Meta-World); a twin shares its original's
    trap_pairs: np.ndarray  # (T, 2) int segment indices (original, twin)
    source_names: np.ndarray  # (S,) str behaviour names
    meta: dict  # env, seed, config, margin, build time, trap checks

    def __len__(self) -> int:
        return self.obs.shape[0]

    @property
    def margin(self) -> int:
        """Steps outside the labeled window on each side (0 in pools built before margins)."""
        return int(self.meta.get("margin", 0))


# ----- behaviours -----


def _random_policy(act_dim: int, rng: np.random.Generator) -> Policy:
    return lambda o: rng.uniform(-1.0, 1.0, act_dim)


def _sac_snapshots(env_name: str, cfg: PoolConfig, progress, cache_dir: str | Path | None) -> dict:
    """Actor weights at evenly spaced points of a SAC run on the true reward, cached beside the pools when
    given a cache folder (the test and validation pools share one run: 5 minutes of SAC on 2 cores)."""
    import torch

    from learner.config import preset
    from learner.loop import Learner

    path = None if cache_dir is None else Path(cache_dir) / (
        f"{env_name}-sac-seed{cfg.policy_seed}-{cfg.sac_steps}x{cfg.sac_checkpoints}-v{builder_version(env_name)}.pt")
    if path is not None and path.exists():
        return torch.load(path, weights_only=True)
    base = preset("cpu", env_name)
    run = replace(base, loop=replace(base.loop, method="sac", seed=cfg.policy_seed, steps=cfg.sac_steps,
                                     threads=cfg.sac_threads))  # fmt: skip
    learner = Learner(run)
    snaps = {}
    for mark in np.linspace(run.loop.seed_steps, cfg.sac_steps, cfg.sac_checkpoints).astype(int):
        learner.run(int(mark), progress=progress)
        snaps[f"sac@{mark}"] = copy.deepcopy(learner.agent.actor.state_dict())
    if path is None:
        return snaps
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(snaps, tmp)
    os.replace(tmp, path)
    return snaps


def _sac_policies(env_name: str, cfg: PoolConfig, progress, cache_dir: str | Path | None) -> list[tuple[str, Policy]]:
    """The snapshots of :func:`_sac_snapshots` as deterministic policies."""
    import torch

    from learner.config import preset
    from learner.sac import Actor

    sac = preset("cpu", env_name).sac
    env = make_env(env_name)
    # One step's forward of a 256×2 actor gains nothing from a second thread, and when another process
    # shares the cores the intra-op threads spin: the rollouts ran 7× slower with two.
    torch.set_num_threads(1)
    out = []
    for name, weights in _sac_snapshots(env_name, cfg, progress, cache_dir).items():
        actor = Actor(env.obs_dim, env.act_dim, sac)
        actor.load_state_dict(weights)
        actor.eval()

        def act(o: np.ndarray, actor=actor) -> np.ndarray:
            with torch.no_grad():
                a, _ = actor(torch.as_tensor(o, dtype=torch.float32)[None], deterministic=True)
            return a[0].numpy()

        out.append((name, act))
    env.close()
    return out


def _scripted_policies(env_name: str) -> list[tuple[str, Policy]]:
    """Meta-World's scripted policy at full speed and at 30 % (slow, often short of the button)."""
    import warnings

    from metaworld.policies import ENV_POLICY_MAP

    pol = ENV_POLICY_MAP[ENVS[env_name].task]()

    def full(o: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips anyway
            # A copy: some policies edit the observation in place (door-open shifts the handle's x by
            # -0.05), which would corrupt the stored segment and break the twins' replay check.
            return np.clip(pol.get_action(o.copy()), -1, 1)

    return [("scripted", full), ("scripted_slow", lambda o: 0.3 * full(o))]


# ----- the builder -----


def build_pool(env_name: str, seed: int = 0, cfg: PoolConfig = PoolConfig(), progress=None,
               cache_dir: str | Path | None = None) -> Pool:  # fmt: skip
    """Roll out every behaviour, cut segments, build trap twins (see the module docstring)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    metaworld = ENVS[env_name].family == "metaworld"
    h, k, m, s = cfg.segment_length, cfg.trap_tail, cfg.margin, cfg.seg_len
    tick = progress or (lambda n: None)
    env_seeds = [seed * 1000 + i for i in range(cfg.env_seeds)]
    # Meta-World: one env (button position) per goal seed; DMC: one env, reset seeds vary the start.
    envs = {g: make_env(env_name, seed=env_seeds[g]) for g in range(cfg.env_seeds if metaworld else 1)}
    policies = _scripted_policies(env_name) if metaworld else _sac_policies(env_name, cfg, tick, cache_dir)
    behaviours: list[tuple[str, Policy, float]] = [
        (f"{name}+noise{noise:g}", pol, noise) for name, pol in policies for noise in cfg.noise_levels
    ]
    behaviours.append(("random", _random_policy(envs[0].act_dim, rng), 0.0))

    segs: list[Rollout] = []
    source: list[int] = []
    group: list[int] = []
    n_eps = 0
    for b, (_, pol, noise) in enumerate(behaviours):
        for e in range(cfg.episodes_per_behaviour):
            g = e % len(envs)
            ep = rollout(envs[g], pol, cfg.episode_steps, int(rng.integers(2**31)), noise, rng)
            tick(cfg.episode_steps)
            n_eps += 1
            offset = int(rng.integers(0, s)) if cfg.episode_steps >= 2 * s else 0  # windows at a random phase
            for start in range(offset, cfg.episode_steps - s + 1, s):
                segs.append(ep.cut(start, s))
                source.append(b)
                group.append(g if metaworld else n_eps)

    # Twins branch from the best behaviour's rollouts: the scripted policy / the last SAC actor.
    best_name, best_pol = policies[0] if metaworld else policies[-1]
    best = next(i for i, (n, _, z) in enumerate(behaviours) if n.startswith(best_name + "+") and z == 0.0)
    twin_source = len(behaviours)
    trap_pairs: list[tuple[int, int]] = []
    checks = {"candidates": 0, "success_differs": 0, "return_agrees_with_success": 0}
    gaps: list[float] = []
    hand_gaps: list[float] = []
    tries, made_here, g = 0, cfg.twins_per_episode, -1
    per_goal = np.zeros(len(envs), int)  # twins kept per goal seed: a held-out goal gets its share
    # Base episodes in a row that gave a Meta-World goal no twin: a goal the policy never solves (door-open's
    # goal seed 6) would otherwise stay the one with fewest twins and take every try left.
    barren, twins_before = np.zeros(len(envs), int), 0
    while len(trap_pairs) < cfg.trap_twins and tries < 20 * cfg.trap_twins:
        tries += 1
        if made_here >= cfg.twins_per_episode:  # a fresh base episode, from the goal seed with fewest twins
            if metaworld and g >= 0:  # DMC has one env: its tries run out as before
                barren[g] = 0 if len(trap_pairs) > twins_before else barren[g] + 1
            if (barren >= BARREN_EPISODES).all():
                break
            g = int(np.argmin(np.where(barren >= BARREN_EPISODES, np.iinfo(int).max, per_goal)))
            twins_before = len(trap_pairs)
            ep_seed = int(rng.integers(2**31))
            ep = rollout(envs[g], best_pol, cfg.episode_steps, ep_seed, cfg.trap_noise, rng,
                         after_success=s if metaworld else None)  # fmt: skip
            tick(len(ep.obs))
            n_eps, made_here = n_eps + 1, 0
        made_here += 1  # every try counts, so a base episode with no usable branch point is left soon
        env = envs[g]
        if metaworld:
            start = metaworld_start(ep, m, h, k, rng)
            if start is None:
                continue
            tail = metaworld_tail(rng, best_pol)
        else:
            start = dmc_start(ep, s, m, h, rng)
            tail = dmc_tail(rng, env.act_dim)
        twin = branch(env, ep, ep_seed, start, s, m + h - k, tail)
        orig = ep.cut(start, s)
        checks["candidates"] += 1
        label = slice(m, m + h)  # what the oracle judges
        gap = float(orig.rewards[label].sum() - twin.rewards[label].sum())
        if metaworld:
            if not (orig.successes[label].any() and not twin.successes[label].any()):
                continue
            checks["success_differs"] += 1
            checks["return_agrees_with_success"] += int(gap > 0)
            if cfg.trap_require_agreement and gap <= 0:
                continue
        elif abs(gap) < cfg.trap_min_gap:
            continue
        gaps.append(gap)
        if metaworld:  # how near the miss is: hand positions (obs[:3], metres) at the window's last step
            hand_gaps.append(float(np.linalg.norm(orig.obs[m + h - 1, :3] - twin.obs[m + h - 1, :3])))
        i = len(segs)
        segs += [orig, twin]
        source += [best, twin_source]
        group += [g, g] if metaworld else [n_eps, n_eps]
        trap_pairs.append((i, i + 1))
        per_goal[g] += 1
        tick(h)
    for env in envs.values():
        env.close()

    stack = lambda i: np.stack([seg[i] for seg in segs])  # noqa: E731
    gaps_a = np.asarray(gaps)
    meta = {
        "env": env_name, "seed": seed, "builder_version": builder_version(env_name), "config": asdict(cfg),
        "margin": m, "segment_length": h,
        "build_s": time.perf_counter() - t0, "segments": len(segs), "trap_twins": len(trap_pairs),
        "trap_checks": {**checks, "tries": tries,
                        "return_gap_mean": float(gaps_a.mean()) if len(gaps) else None,
                        "return_gap_abs_median": float(np.median(np.abs(gaps_a))) if len(gaps) else None,
                        "original_wins_by_return": float((gaps_a > 0).mean()) if len(gaps) else None,
                        "final_hand_gap_cm_median": 100 * float(np.median(hand_gaps)) if hand_gaps else None},
    }  # fmt: skip
    names = [n for n, _, _ in behaviours] + ["trap_twin"]
    src = np.asarray(source)
    rets = stack(2)[:, m : m + h].sum(1)
    meta["behaviour_returns"] = {names[b]: float(rets[src == b].mean()) for b in np.unique(src)}
    return Pool(stack(0), stack(1), stack(2), stack(3), src, np.asarray(group),
                np.asarray(trap_pairs, np.int64).reshape(-1, 2), np.asarray(names), meta)  # fmt: skip


def default_config(env_name: str) -> PoolConfig:
    """The pool config used for ``env_name``: Meta-World rolls out more, shorter-lived scripted episodes."""
    if ENVS[env_name].family == "metaworld":
        # Base episodes press once, so one branch point (with several tails) per base episode.
        return PoolConfig(episodes_per_behaviour=20, twins_per_episode=4)
    return PoolConfig(trap_twins=1400)  # twins' groups are episodes: ~20 % (≥ 200 on every seed) held out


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
    pool = build_pool(env_name, seed, cfg, progress, cache_dir or DEFAULT_CACHE)
    save_pool(pool, path)
    return pool, False
