"""Segment pairs cut from rollouts of a source, with what rendering needs: what ``preflab pairs make`` writes.

A source is chosen by name (``SOURCES``): ``random`` (uniform actions in [-1, 1]), ``scripted`` (Meta-World's own
``metaworld.policies``; dm_control has none) or ``checkpoint:PATH`` (a learner checkpoint's SAC actor, acting
deterministically). Each episode is cut into consecutive segments of ``segment_length`` steps (the tail that
does not fill one is dropped); segments from a few episodes are shuffled together and paired, so memory holds
a pool of segments, never the whole file. dm_control episodes start from a fresh reset seed each; Meta-World
resets to one fixed start per goal, so each Meta-World episode gets its own goal (env seed), recorded in the
side's ``scene`` and ``meta``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from learner.config import LoopConfig, SACConfig
from learner.envs import ENVS, Env, make_env
from learner.pair_files import PairRecord, Side

Policy = Callable[[np.ndarray], np.ndarray]  # (obs_dim,) float32 -> (act_dim,) in [-1, 1]
#: Segments pooled (from several episodes) before shuffling them into pairs.
POOL_SEGMENTS = 64
MAX_PAIRS = 1_000_000
MAX_SEED = 2**31 - 1


@dataclass(frozen=True)
class MakeConfig:
    """What ``preflab pairs make`` rolls out."""

    env: str
    """Env name (learner.envs.ENV_NAMES)."""
    source: str = "random"
    """``random``, ``scripted``, ``checkpoint:PATH`` (a checkpoint folder, or a run's folder of them) or ``run:ID``
    (a run's stored pairs, read by ``app.store.run_segments``: the learner never opens the database)."""
    pairs: int = 100
    """Pairs to write (each takes two segments)."""
    seed: int = 0
    """Seeds actions, reset seeds, Meta-World goals and the pairing; the same seed gives the same file."""
    segment_length: int = LoopConfig.segment_length
    """Steps per segment: the learner's default, what annotators judge in a live run."""

    def __post_init__(self):
        if self.env not in ENVS:
            raise ValueError(f"unknown env {self.env!r}; choose one of {', '.join(ENVS)}")
        if not 1 <= self.pairs <= MAX_PAIRS:
            raise ValueError(f"pairs must be in 1..{MAX_PAIRS:,}, not {self.pairs}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in 0..{MAX_SEED}, not {self.seed}")
        if not 1 <= self.segment_length <= ENVS[self.env].episode_length:
            raise ValueError(f"segment_length must be in 1..{ENVS[self.env].episode_length} for {self.env}, "
                             f"not {self.segment_length}")  # fmt: skip


@dataclass(frozen=True)
class Source:
    """A policy and what identifies it (``fingerprint`` goes into pair ids: another policy, other ids)."""

    kind: str
    policy: Policy
    fingerprint: str
    describe: str  # what ``meta.source`` says


# ---- sources -------------------------------------------------------------------------------------


def random_source(env_name: str, env: Env, rng: np.random.Generator, arg: str) -> Source:
    """Uniform random actions in [-1, 1]."""
    return Source("random", lambda obs: rng.uniform(-1.0, 1.0, env.act_dim), "random", "random")


def scripted_source(env_name: str, env: Env, rng: np.random.Generator, arg: str) -> Source:
    """Meta-World's scripted policy for the task (``metaworld.policies``)."""
    if ENVS[env_name].family != "metaworld":
        raise ValueError(f"no scripted policy for {env_name}: DeepMind Control ships none (Meta-World's "
                         "metaworld.policies cover its tasks); use --source random or checkpoint:PATH")  # fmt: skip
    import warnings

    from metaworld.policies import ENV_POLICY_MAP

    task = ENVS[env_name].task
    if task not in ENV_POLICY_MAP:
        raise ValueError(f"metaworld.policies has no policy for {task}")
    scripted = ENV_POLICY_MAP[task]()

    def act(obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips anyway
            return scripted.get_action(obs.copy())  # a copy: some policies edit the observation in place

    return Source("scripted", act, f"scripted:{task}", f"scripted:{task}")


def checkpoint_source(env_name: str, env: Env, rng: np.random.Generator, arg: str) -> Source:
    """The SAC actor of a learner checkpoint, acting deterministically (the tanh of its mean)."""
    import torch

    from learner.checkpoint import read_nets_and_state, resolve_checkpoint
    from learner.sac import Actor

    if not arg:
        raise ValueError("checkpoint needs a path: --source checkpoint:PATH")
    folder = resolve_checkpoint(arg)
    nets, state = read_nets_and_state(folder)
    config = state.get("config", {})
    trained_on = config.get("loop", {}).get("env")
    if trained_on != env_name:
        raise ValueError(f"{folder} holds an actor for {trained_on!r}, not {env_name!r}")
    names = {f.name for f in fields(SACConfig)}
    sac = SACConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.get("sac", {}).items()
                       if k in names})  # fmt: skip
    actor = Actor(env.obs_dim, env.act_dim, sac)
    weights = nets["agent"]["actor"]
    actor.load_state_dict(weights)
    actor.eval()
    digest = hashlib.sha256()
    for key in sorted(weights):
        digest.update(key.encode())
        digest.update(weights[key].numpy().tobytes())

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a, _ = actor(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=True)
        return a[0].numpy()

    return Source("checkpoint", act, f"checkpoint:{digest.hexdigest()[:16]}", f"checkpoint:{Path(folder).name}")


SOURCES: dict[str, Callable[[str, Env, np.random.Generator, str], Source]] = {
    "random": random_source,
    "scripted": scripted_source,
    "checkpoint": checkpoint_source,
}


def make_source(spec: str, env_name: str, env: Env, rng: np.random.Generator) -> Source:
    """The source a ``--source`` spec names (``random``, ``scripted``, ``checkpoint:PATH``)."""
    kind, _, arg = spec.partition(":")
    if kind not in SOURCES:
        # run:ID needs the database, which the learner never opens: app.store.run_segments serves it
        hint = " (run:ID cuts a run's stored pairs: `preflab pairs make --db URL`)" if kind == "run" else ""
        raise ValueError(f"unknown source {spec!r}; use random, scripted or checkpoint:PATH{hint}")
    if kind != "checkpoint" and arg:
        raise ValueError(f"source {kind} takes no argument, not {spec!r}")
    return SOURCES[kind](env_name, env, rng, arg)


# ---- rollouts and pairing ------------------------------------------------------------------------


@dataclass
class _Segment:
    side: Side
    meta: dict


class _Episodes:
    """Env instances for successive episodes: one dm_control env reset with new seeds, or (Meta-World) a
    new env, hence a new goal, per episode (its resets return the same start whatever the seed)."""

    def __init__(self, env_name: str, seed: int, rng: np.random.Generator):
        self.name, self.rng = env_name, rng
        self.metaworld = ENVS[env_name].family == "metaworld"
        self.env = make_env(env_name, seed=seed)

    def next(self) -> tuple[Env, np.ndarray, dict]:
        draw = int(self.rng.integers(MAX_SEED))
        if self.metaworld:
            self.env.close()
            self.env = make_env(self.name, seed=draw)
            return self.env, self.env.reset(), {"env_seed": draw}
        return self.env, self.env.reset(seed=draw), {"reset_seed": draw}

    def close(self) -> None:
        self.env.close()


def _episode_segments(env: Env, obs: np.ndarray, policy: Policy, length: int, episode: int, meta: dict,
                      wanted: int) -> Iterator[_Segment]:  # fmt: skip
    """Roll one episode out, yielding each full segment as it completes (at most ``wanted``)."""
    h, scene = length, env.scene()
    buf_obs = np.empty((h, env.obs_dim), np.float32)
    buf_act = np.empty((h, env.act_dim), np.float32)
    buf_rew = np.empty(h, np.float32)
    buf_states = np.empty((h, env.state_dim), np.float64)
    t = made = 0
    while made < wanted:
        i = t % h
        buf_states[i] = env.physics_state()  # the state in which obs was observed (as the replay buffer)
        buf_obs[i] = obs
        # Stored exactly as applied: float32 in [-1, 1], so stepping a fresh env with the file's actions
        # reproduces its states.
        buf_act[i] = np.clip(policy(obs), -1.0, 1.0)
        step = env.step(buf_act[i].astype(np.float64))
        buf_rew[i] = step.reward
        obs, t = step.obs, t + 1
        if i == h - 1:
            made += 1
            yield _Segment(Side(buf_obs.copy(), buf_act.copy(), buf_rew.copy(), buf_states.copy(), scene),
                           {"episode": episode, "start": t - h, **meta})
        if step.terminated or step.truncated:
            return


def _ids(cfg: MakeConfig, source: Source) -> tuple[str, str]:
    key = f"{cfg.env}|{source.fingerprint}|{cfg.seed}|{cfg.segment_length}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return f"pairs-{cfg.env}-{digest}", f"{cfg.env}-{digest}"


def make_pairs(cfg: MakeConfig) -> Iterator[PairRecord]:
    """``cfg.pairs`` unlabeled, renderable pairs, made lazily; the same config gives the same pairs. The env and
    the source are set up at once, so a bad source raises here, before anything is rolled out or written."""
    rng = np.random.default_rng(cfg.seed)
    episodes = _Episodes(cfg.env, cfg.seed, rng)
    try:
        source = make_source(cfg.source, cfg.env, episodes.env, rng)
    except BaseException:
        episodes.close()
        raise
    return _generate(cfg, episodes, source, rng)


def _generate(cfg: MakeConfig, episodes: _Episodes, source: Source, rng: np.random.Generator
              ) -> Iterator[PairRecord]:  # fmt: skip
    try:
        run_id, prefix = _ids(cfg, source)
        pool: list[_Segment] = []
        made = episode = 0
        while made < cfg.pairs:
            need = 2 * (cfg.pairs - made) - len(pool)
            while need > 0 and len(pool) < POOL_SEGMENTS:
                env, obs, meta = episodes.next()
                got = list(_episode_segments(env, obs, source.policy, cfg.segment_length, episode, meta, need))
                if not got:
                    raise RuntimeError(f"{cfg.env}'s episodes end before one {cfg.segment_length}-step segment")
                pool += got
                need -= len(got)
                episode += 1
            order = rng.permutation(len(pool))
            pool = [pool[i] for i in order]
            while len(pool) >= 2 and made < cfg.pairs:
                left, right = pool.pop(), pool.pop()
                meta = {"made_by": "preflab pairs make", "source": source.describe, "seed": cfg.seed,
                        "left": left.meta, "right": right.meta}  # fmt: skip
                yield PairRecord(f"{prefix}-{made:06d}", cfg.env, cfg.segment_length, left.side, right.side,
                                 None, run_id, {"meta": meta, "tags": []})  # fmt: skip
                made += 1
    finally:
        episodes.close()
