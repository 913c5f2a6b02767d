"""A run's whole configuration, the named presets, and ``--set KEY=VALUE`` overrides."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field, fields, replace

from learner.envs import ENVS
from learner.reward_model import RewardConfig
from learner.sac import SACConfig
from learner.semi import SemiConfig


@dataclass(frozen=True)
class LoopConfig:
    """The PEBBLE loop's schedule; defaults are the paper's where it gives one."""

    env: str = "walker_walk"
    """Environment name (learner.envs.ENV_NAMES)."""
    method: str = "pebble"
    """Reward-learning method: sac (true reward, no feedback), pebble, pl, surf, cr, fixmatch, ns, strapper."""
    seed: int = 0
    """Seeds env, networks, buffer sampling and the scripted teacher."""
    steps: int = 500_000
    """Environment steps in total."""
    seed_steps: int = 1000
    """Uniform-random steps before any learning (PEBBLE's num_seed_steps)."""
    unsup_steps: int = 10_000
    """Steps of state-entropy pre-training before the first feedback (paper)."""
    feedback_every: int = 20_000
    """Env steps between feedback sessions (paper: 5,000 Meta-World, 20,000 Walker, 30,000 Quadruped)."""
    budget: int = 100
    """Maximum labels over the run (paper Table hyper)."""
    queries_per_session: int = 10
    """Pairs shown to the teacher per session (paper Table hyper)."""
    segment_length: int = 50
    """Steps per segment (paper)."""
    query_scheme: str = "disagreement"
    """Selection after the first (uniform) session (paper: disagreement)."""
    large_batch: int = 10
    """Candidate pool = large_batch × queries_per_session (PEBBLE's default)."""
    teacher: str = "oracle"
    """Scripted teacher spec (learner.teachers.make_teacher), e.g. "oracle", "mistake:eps=0.1"."""
    reset_update: int = 100
    """SAC updates right after the critic reset that follows pre-training (PEBBLE)."""
    eval_pairs: int = 256
    """Held-out oracle-labeled pairs drawn at each session to measure reward-model accuracy."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (used when the loop runs under the app)."""
    checkpoint_keep: int = 3
    """Newest checkpoints kept on disk."""
    poll_every: int = 50
    """Env steps between polls for a person's answers while queries are outstanding."""
    unsup_k: int = 5
    """k of the k-NN state-entropy estimate (PEBBLE)."""
    threads: int = 0
    """torch intra-op threads; 0 = all cores."""
    replay_capacity: int = 0
    """Replay slots; 0 = ``steps`` (PEBBLE keeps every transition)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything one learner run needs, one frozen dataclass per component."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    semi: SemiConfig = field(default_factory=SemiConfig)

    def sections(self) -> dict[str, object]:
        """Component configs by section name (the prefix in ``--set section.key=value``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def as_dict(self) -> dict:
        """Plain nested dict (JSON-ready)."""
        return dataclasses.asdict(self)


PRESETS = ("cpu", "paper")

# Table `hyper` of the paper (learning rate, feedback frequency, budget/queries) per env family.
_PAPER_LR = {"walker_walk": 5e-4, "quadruped_walk": 1e-4, "cheetah_run": 5e-4, "cartpole_swingup": 5e-4}
_PAPER_FEEDBACK = {"walker_walk": 20_000, "quadruped_walk": 30_000}


def preset(name: str, env: str) -> RunConfig:
    """The named preset for ``env``: ``paper`` (Table hyper's sizes, for a GPU) or ``cpu`` (2 cores)."""
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    metaworld = ENVS[env].family == "metaworld"
    if name == "paper":
        sac = SACConfig(
            hidden_dim=256 if metaworld else 1024, hidden_depth=3 if metaworld else 2,
            batch_size=512 if metaworld else 1024, lr=3e-4 if metaworld else _PAPER_LR[env],
        )
        loop = LoopConfig(
            env=env, steps=1_000_000 if metaworld else 500_000,
            feedback_every=5000 if metaworld else _PAPER_FEEDBACK.get(env, 20_000),
            budget=2000 if metaworld else 100, queries_per_session=25 if metaworld else 10,
        )
        return RunConfig(loop=loop, sac=sac)
    # cpu: networks small enough for ~50 env steps/s on 2 cores, and a schedule that spends a budget
    # of 100 labels within a 50k-step run (11 sessions of 10 from step 6,000 on).
    sac = SACConfig(hidden_dim=256, hidden_depth=2, batch_size=256, lr=3e-4 if metaworld else 5e-4)
    loop = LoopConfig(
        env=env, steps=50_000, unsup_steps=5000, feedback_every=4000, budget=100, queries_per_session=10,
    )
    return RunConfig(loop=loop, sac=sac)


def parse_value(value: str, typ):
    """Parse a --set value string as the annotated type ``typ`` (bool, int, float, str, tuples)."""
    origin = typing.get_origin(typ)
    if typ is bool:
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {value!r}")
    if origin is tuple:
        return tuple(parse_value(v, t) for v, t in zip(value.split(","), typing.get_args(typ), strict=True))
    return typ(value)


def apply_overrides(cfg: RunConfig, overrides: list[str]) -> RunConfig:
    """Apply ``KEY=VALUE`` strings; KEY is a field name, or ``section.field`` where names repeat."""
    sections = dict(cfg.sections())
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        if "." in key:
            sec_name, _, name = key.partition(".")
            owners = [sec_name] if sec_name in sections else []
        else:
            name = key
            owners = [s for s, c in sections.items() if name in {f.name for f in fields(c)}]
        owners = [s for s in owners if name in {f.name for f in fields(sections[s])}]
        if not owners:
            known = sorted(f"{s}.{f.name}" for s, c in sections.items() for f in fields(c))
            raise ValueError(f"unknown config field {key!r}; known: {', '.join(known)}")
        if len(owners) > 1:
            raise ValueError(f"{key!r} is ambiguous; write one of {', '.join(f'{s}.{name}' for s in owners)}")
        sec = sections[owners[0]]
        hints = typing.get_type_hints(type(sec))
        try:
            parsed = parse_value(value, hints[name])
        except (ValueError, TypeError) as exc:
            raise ValueError(f"--set {key}: {exc}") from None
        sections[owners[0]] = replace(sec, **{name: parsed})
    return RunConfig(**sections)
