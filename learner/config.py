"""A run's whole configuration: one frozen dataclass per component, the named presets, ``--set`` overrides.

The component configs live here rather than beside their components so that every module can import
them without importing each other (``augment`` and ``semi`` both need ``SemiConfig``).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field, fields, replace


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters; defaults are the `cpu` preset, the paper's Table `hyper` is `paper`."""

    hidden_dim: int = 256
    """Units per hidden layer (paper: 1024 DMC, 256 Meta-World)."""
    hidden_depth: int = 2
    """Hidden layers (paper: 2 DMC, 3 Meta-World)."""
    batch_size: int = 256
    """Minibatch size (paper: 1024 DMC, 512 Meta-World)."""
    lr: float = 5e-4
    """Actor and critic learning rate (paper: 5e-4 Walker, 1e-4 Quadruped, 3e-4 Meta-World)."""
    alpha_lr: float = 1e-4
    """Temperature learning rate (pytorch_sac / PEBBLE default)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas (paper)."""
    tau: float = 0.005
    """Critic target EMA rate (paper)."""
    gamma: float = 0.99
    """Discount (paper)."""
    init_temperature: float = 0.1
    """Initial α (paper)."""
    learnable_temperature: bool = True
    """Tune α towards the target entropy −|A| (PEBBLE)."""
    critic_target_update_every: int = 2
    """Updates between target-network EMA steps (paper)."""
    actor_update_every: int = 1
    """Updates between actor/α steps (pytorch_sac)."""
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    """Range of the actor's log standard deviation (pytorch_sac)."""


@dataclass(frozen=True)
class RewardConfig:
    """Reward-model hyperparameters; defaults follow PEBBLE / B-Pref (``reward_model.py``)."""

    reward_ensemble_size: int = 3
    """Members in the ensemble: B-Pref ``ensemble_size=3``, STRAPPER Table hyper."""
    reward_hidden_dim: int = 256
    """Units per hidden layer: B-Pref ``gen_net(H=256)``; STRAPPER uses 256 on Meta-World."""
    reward_hidden_depth: int = 3
    """Hidden layers (LeakyReLU): B-Pref ``gen_net(n_layers=3)``."""
    reward_lr: float = 3e-4
    """Adam learning rate: B-Pref ``reward_lr=0.0003``."""
    reward_batch_size: int = 128
    """Labeled pairs per minibatch and member: B-Pref ``train_batch_size=128``."""
    reward_updates: int = 0
    """Fewest minibatch updates per fit, no early stop (SURF's schedule, see ``schedule_updates``); with
    ``reward_update_epochs`` both 0: PEBBLE's ``reward_epochs`` rule. Presets set it per env family."""
    reward_update_epochs: float = 0.0
    """Updates per fit also ≥ ceil(this · labels / batch): SURF ``reward_update`` (200 there)."""
    reward_epochs: int = 50
    """With ``reward_updates=0``: most passes over the labels per fit (B-Pref ``reward_update``)."""
    reward_target_accuracy: float = 0.97
    """With ``reward_updates=0``: stop once an epoch's train accuracy exceeds this (B-Pref ``> 0.97``)."""
    reward_leaky_slope: float = 0.01
    """Hidden activation slope: B-Pref uses ``nn.LeakyReLU()`` (PyTorch default 0.01)."""


#: Reward-learning schedule per env family, (updates, epochs): a fit runs
#: ``max(updates, ceil(epochs · labels / batch))`` minibatch updates (SURF: ``ceil(reward_update · labels /
#: batch)`` with reward_update = 200, no early stop). Chosen on the validation pools (pool seed 1, never the
#: test split) from pebble's held-out accuracy against updates at 50-1000 labels, 5 seeds, with the
#: benchmark's nets (3 × 64×2, batch 64): the cheapest rule whose mean accuracy over the five budgets is
#: within 0.002 of the best rule's (docs/benchmarks.md, "The schedule"). Walker: 800/800/800/1563/3125
#: updates, accuracy still rising at 1000 labels; button-press: 800/.../1563, where 50 labels overfit past
#: ~400 updates (0.926 at 400, 0.913 at 800, 0.845 at 3200).
REWARD_SCHEDULES: dict[str, tuple[int, float]] = {"dmc": (800, 200.0), "metaworld": (800, 100.0)}

#: The reward nets the schedule was chosen with, and the ``cpu`` preset's: 3 × 64×2, batch 64 (the paper's
#: 3 × 256×3, batch 128 make one strapper fit of 2 × 800 updates take 10-20 minutes on 2 cores).
CPU_REWARD_NETS = {"reward_hidden_dim": 64, "reward_hidden_depth": 2, "reward_batch_size": 64}
#: Unlabeled pairs per labeled pair in a minibatch on CPUs: SURF's yaml (its README and the paper: 4).
CPU_SEMI_MU = 1


def reward_schedule(family: str) -> tuple[int, float]:
    """(updates, epochs) of ``family``'s schedule (see :data:`REWARD_SCHEDULES`)."""
    return REWARD_SCHEDULES[family]


def schedule_updates(n_labels: int, cfg: RewardConfig) -> int | None:
    """Minibatch updates of one fit on ``n_labels`` labels: ``max(reward_updates, ceil(epochs · n / batch))``;
    None when neither is set (PEBBLE's early-stopping epochs)."""
    if not cfg.reward_updates and not cfg.reward_update_epochs:
        return None
    by_epochs = math.ceil(cfg.reward_update_epochs * max(1, n_labels) / cfg.reward_batch_size)
    return max(cfg.reward_updates, by_epochs)


#: The peer knobs at the values that read Eq. peerloss literally (α = 1 from the first update, the exact CE, the
#: student's lr as is, SURF's μ × batch unlabeled pairs): what ``strapper-paper`` always runs, and what every fit
#: ran before the knobs existed (issue 24).
PAPER_PEER = {"semi_peer_alpha": 1.0, "semi_peer_bounded": False, "semi_peer_warmup": 0.0, "semi_peer_ramp": 0.0,
              "semi_peer_lr_scale": False, "semi_unlabeled_batch": "fixed"}  # fmt: skip
#: ``SemiConfig.semi_unlabeled_batch`` values: per-member unlabeled minibatch of μ × the batch size or μ × the
#: labeled minibatch.
UNLABELED_BATCHES = ("fixed", "labeled")


@dataclass(frozen=True)
class SemiConfig:
    """Semi-supervised knobs; sources: SURF (``alinlab/SURF`` README and yaml) and STRAPPER §5."""

    unlabeled_ratio: int = 10
    """Unlabeled pairs per labeled pair: STRAPPER §5.1 and SURF ``inv_label_ratio=10``."""
    semi_large_budget: int = 1000
    """Budget from which ``semi_large_budget_ratio`` applies: STRAPPER §5.1."""
    semi_large_budget_ratio: int = 100
    """Unlabeled ratio at budgets ≥ ``semi_large_budget``: STRAPPER §5.1 (SURF walker: 100)."""
    semi_threshold: float = 0.99
    """τ: a pseudo-label is kept when max(P, 1-P) ≥ τ; SURF README ``threshold_u=0.99`` (yaml 0.95)."""
    semi_lambda: float = 1.0
    """λ, weight of the unlabeled loss: SURF ``lambda_u=1``."""
    semi_mu: int = 4
    """Unlabeled pairs per labeled pair in a minibatch: SURF README ``mu=4``."""
    semi_crop_window: int = 5
    """w: segments are sampled H + 2w steps and labeled on the centre H (SURF ``dataaug_window=5``)."""
    semi_crop_range: int = 5
    """c: crop length ~ U{H-c, ..., H+c}, anywhere in the H + 2w steps: SURF ``crop_range=5``."""
    semi_amp_low: float = 0.995
    """Amplitude scaling s·z, z ~ U[low, high], lower end: STRAPPER §5.2."""
    semi_amp_high: float = 1.005
    """Amplitude scaling upper end: STRAPPER §5.2."""
    semi_crop_aligned: bool = True
    """One crop start for both sides of a pair; SURF draws one per side (False). Chosen on the validation
    pools: +0.03 to +0.15 on button-press at 50 labels for surf/cr/fixmatch/ns, strapper a tie, walker
    within ±0.009 (docs/benchmarks.md, ablation)."""
    semi_peer_alpha: float = 0.1
    """α of the peer term; Eq. peerloss has 1 (``strapper-paper``), 0 turns STRAPPER into NS-with-crops. 0.1 was
    chosen on the validation pools (aligned starts, 5 paired seeds): ≥ α = 1 and ≥ the bounded α = 1 in all four
    env × budget cells, +0.086 / +0.036 on button-press at 50 / 200 labels (docs/benchmarks.md, issue 24)."""
    semi_peer_bounded: bool = False
    """Peer term on Liu & Guo's stable CE −(y·log(P + ε) + (1−y)·log(1−P + ε)), ε = 1e-5: each pair's ℓ(P(σ_n1), ỹ_n2)
    ≤ −log ε ≈ 11.5 nats and its push fades past |logit| ≈ 11.5 (labeled, pseudo-label terms keep the exact CE);
    False: Eq. peerloss's exact CE, unbounded as P → 0 or 1 on the wrong side (the paper states no bound)."""
    semi_peer_warmup: float = 0.0
    """Share of each student fit's updates (the schedule's, or with PEBBLE's early stop the most it may run) with
    α = 0 before the ramp (Liu & Guo's code; the paper has none)."""
    semi_peer_ramp: float = 0.0
    """Share of the student's updates, after the warm-up, over which α rises linearly from 0 to
    ``semi_peer_alpha`` (Liu & Guo's code); 0: full α from the end of the warm-up (the paper: from update 0)."""
    semi_peer_lr_scale: bool = False
    """Student's Adam lr is ``reward_lr / (1 + α_t)`` at each update, α_t the scheduled α (Liu & Guo's code);
    False: ``reward_lr`` throughout (the paper)."""
    semi_unlabeled_batch: str = "fixed"
    """Unlabeled pairs per member minibatch, every SSL method: "fixed" is μ × ``reward_batch_size`` (SURF's, whatever
    the labels); "labeled" is μ × the labeled minibatch fit draws, μ × min(``reward_batch_size``, labels)."""
    semi_iterations: int = 1
    """Teacher -> student rounds per call (ns, strapper); Algorithm 1 does one per feedback session."""
    semi_student_reinit: bool = False
    """Fresh student weights each round (Noisy Student) instead of continuing the teacher (Algorithm 1)."""

    def __post_init__(self) -> None:
        if self.semi_unlabeled_batch not in UNLABELED_BATCHES:
            raise ValueError(f"semi_unlabeled_batch must be one of {', '.join(UNLABELED_BATCHES)}, "
                             f"got {self.semi_unlabeled_batch!r}")  # fmt: skip
        if not (0 <= self.semi_peer_warmup and 0 <= self.semi_peer_ramp and self.semi_peer_warmup
                + self.semi_peer_ramp <= 1):  # fmt: skip
            raise ValueError("semi_peer_warmup and semi_peer_ramp are shares of the updates: ≥ 0, summing to ≤ 1")


@dataclass(frozen=True)
class LoopConfig:
    """The PEBBLE loop's schedule; defaults are the paper's where it gives one."""

    env: str = "walker_walk"
    """Environment name (learner.envs.ENV_NAMES)."""
    method: str = "pebble"
    """Reward-learning method: sac (true reward, no feedback), pebble, pl, surf, cr, fixmatch, ns, strapper,
    strapper-paper (Eq. peerloss read literally, whatever the peer knobs say)."""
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
    """Steps per segment a teacher judges (paper)."""
    crop_margin: int = 5
    """Extra steps sampled on each side of every queried and unlabeled segment (SURF: H + 2w, w =
    ``dataaug_window`` = 5); the teacher sees the centre H, temporal crops may use the margins."""
    query_recent_episodes: int = 100
    """Query and unlabeled candidates come from the newest this many episodes (B-Pref keeps its last 100
    trajectories); 0: the whole buffer."""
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
    eval_every: int = 10_000
    """Env steps between deterministic evaluations, plus one at the end (B-Pref ``eval_frequency``); 0: none."""
    eval_episodes: int = 10
    """Episodes per evaluation, mean action on the true reward (B-Pref ``num_eval_episodes``); at most 100."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (used when the loop runs under the app)."""
    checkpoint_keep: int = 3
    """Newest checkpoints kept on disk."""
    poll_every: int = 50
    """Env steps between polls for a person's answers while queries are outstanding."""
    ask_early: bool = False
    """Under a person: post the next session as soon as fewer than ``ask_early_below`` queries wait for a
    first answer, instead of at the next ``feedback_every`` point, so annotators are not left waiting
    (the app turns it on for human runs). Scripted teachers answer at once and are never asked early."""
    first_ask_step: int = 0
    """Under a person: post the first session at this env step (at least one segment per query of it in the
    buffer), from the steps stored so far, instead of at the end of pre-training (0: there, the paper's
    schedule). Its answers are fitted when pre-training ends, so pre-training runs as long as ever and
    people are not kept waiting through it (the app sets it for human runs, issue 29)."""
    ask_early_below: int = 3
    """Queries still unanswered when the next session is posted early (at most ``queries_per_session``):
    render lead for the next pairs."""
    ask_check_every: int = 10
    """Env steps between looks at the queue for ``ask_early`` (one small SQL count under the app)."""
    fit_in_background: bool = False
    """Fit the reward model in a thread on a copy while the agent keeps stepping, polling and asking (the
    app turns it on for human runs, with ``ask_early``). Off by default: results would depend on timing."""
    unsup_k: int = 5
    """k of the k-NN state-entropy estimate (PEBBLE)."""
    threads: int = 0
    """torch intra-op threads; 0 = all cores."""
    device: str = "cpu"
    """torch device of SAC and the reward model: cpu, cuda, cuda:N or auto (a GPU when one is visible). Where a
    run computes, not what: journals and checkpoints ignore it, as they do ``threads``."""
    replay_capacity: int = 0
    """Replay slots; 0 = ``steps`` (PEBBLE keeps every transition)."""
    fresh_teacher: bool = True
    """ns / strapper: each session after the first fits its teacher from fresh weights, not from the last
    student (Algorithm 1). A continued teacher could not refit the labels (train 0.68-0.93 on cartpole,
    issue 24): the peer term's saturated rewards carry over. Each session is then the fit the reward
    benchmark validated. pebble and the other methods continue their model, as B-Pref does."""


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
    from learner.envs import ENVS  # mujoco: imported only when a preset is built

    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    metaworld = ENVS[env].family == "metaworld"
    updates, epochs = reward_schedule(ENVS[env].family)
    reward = RewardConfig(reward_updates=updates, reward_update_epochs=epochs)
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
        return RunConfig(loop=loop, sac=sac, reward=reward)
    # cpu: networks small enough for ~50 env steps/s on 2 cores, and a schedule that spends a budget
    # of 100 labels within a 50k-step run (11 sessions of 10 from step 6,000 on). The reward nets are the
    # ones the schedule was validated with (the benchmark's).
    sac = SACConfig(hidden_dim=256, hidden_depth=2, batch_size=256, lr=3e-4 if metaworld else 5e-4)
    loop = LoopConfig(
        env=env, steps=50_000, unsup_steps=5000, feedback_every=4000, budget=100, queries_per_session=10,
        eval_every=5000,  # ten points on the curve; 10 DMC episodes take ~10 s, a 50k-step run ~1000 s
    )
    return RunConfig(loop=loop, sac=sac, reward=replace(reward, **CPU_REWARD_NETS),
                     semi=SemiConfig(semi_mu=CPU_SEMI_MU))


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
