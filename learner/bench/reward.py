"""`preflab bench reward`: label efficiency of reward learning alone, per method, budget and seed.

For each seed the pool (or a JSONL file of pairs) is split into train and held-out parts
(``learner/bench/split.py``); for each budget N, N labeled pairs come from a ScriptedTeacher (judging
each pair's labeled window) and ``unlabeled_ratio_for(N)·N`` unlabeled pairs from the train part;
every method trains a fresh RewardEnsemble (the same initial weights per seed) on the same data with
``learner.semi.train_reward`` and the same schedule of updates per fit (self-training fits a teacher
and then a student, each with the whole schedule). ``pebble`` also records its held-out accuracy at
multiples of the schedule (``curve``): the equal-update and equal-wall-clock comparisons read it.
Held-out metrics: preference accuracy against the oracle, accuracy on the similarity-trap pairs
alone, Spearman of predicted vs true segment returns. Fits run through a ``Runner`` (a local process
pool by default); outputs are written by ``learner/bench/report.py``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Collection
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from learner.bench.fit_log import FitLog, fingerprint
from learner.bench.pairs_jsonl import read_pairs
from learner.bench.pool import PoolConfig, default_config, get_pool
from learner.bench.report import Baseline, write_outputs
from learner.bench.runner import Runner, make_runner
from learner.bench.split import Split, file_split, pool_split
from learner.bench.task import Shared
from learner.config import (
    CPU_REWARD_NETS,
    CPU_SEMI_MU,
    PAPER_PEER,
    RewardConfig,
    SemiConfig,
    reward_schedule,
    schedule_updates,
)
from learner.device import resolve_device
from learner.envs import ENVS
from learner.reward_model import RewardEnsemble
from learner.semi import METHODS, train_reward, unlabeled_ratio_for
from learner.teachers import ScriptedTeacher, TeacherConfig, make_teacher
from learner.unlabeled import PairSet

DEFAULT_METHODS = ("pebble", "pl", "surf", "cr", "fixmatch", "ns", "strapper")


@dataclass(frozen=True)
class BenchConfig:
    """Settings of one reward benchmark: the CPU-size tier by default (see docs/benchmarks.md)."""

    reward: RewardConfig = field(default_factory=lambda: RewardConfig(**CPU_REWARD_NETS))
    """Reward nets: 3 members (paper), 64×2, batch 64 (the paper's 256×3, batch 128 is the size-check tier).
    ``reward_updates`` / ``reward_update_epochs`` 0: the env family's schedule (``config.REWARD_SCHEDULES``)."""
    semi: SemiConfig = field(default_factory=lambda: SemiConfig(semi_mu=CPU_SEMI_MU))
    """SSL knobs: SURF / STRAPPER defaults, but μ = 1 unlabeled per labeled pair in a minibatch (SURF's
    yaml; its README has 4, the size-check tier's) so the main tier fits the machine."""
    pool: PoolConfig | None = None
    """How the generated pool is built; None: ``pool.default_config(env)`` (ignored with a JSONL file)."""
    pool_seed: int = 0
    """Seed of the generated pool: 0 is the test pool the tables report; 1 the validation pool that
    schedules and thresholds are chosen on (other goal seeds, another SAC run)."""
    trap_fraction: float = 0.1
    """Share of trap twins among labeled and unlabeled pairs (capped by the twins available)."""
    test_fraction: float = 0.2
    """Share of groups (generated pool: episodes / goal seeds) or pairs (JSONL) held out for evaluation."""
    eval_pairs: int = 1000
    """Random held-out pairs (generated pool), plus every held-out trap twin."""
    curve: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
    """pebble's held-out accuracy is also measured after these multiples of the schedule's updates."""
    margin: int = 0
    """JSONL pairs only: steps on each side outside the labeled window (a generated pool knows its own)."""
    device: str = "cpu"
    """torch device of the fits (cpu, cuda, cuda:N, auto); where, not what: journals leave it out."""


def quick_config() -> BenchConfig:
    """Tiny networks, a short schedule and a tiny pool: the whole benchmark in well under a minute."""
    return BenchConfig(
        reward=RewardConfig(reward_hidden_dim=32, reward_hidden_depth=1, reward_batch_size=32, reward_lr=1e-3,
                            reward_updates=60),
        pool=PoolConfig(episode_steps=180, episodes_per_behaviour=4, noise_levels=(0.0, 0.5), sac_steps=1100,
                        sac_checkpoints=2, env_seeds=4, trap_twins=24, twins_per_episode=4),
        eval_pairs=200, curve=(1.0, 2.0),
    )  # fmt: skip


def paper_config() -> BenchConfig:
    """The size-check tier: the paper's reward nets (3 × 256×3, batch 128) and SURF's μ = 4."""
    return BenchConfig(reward=RewardConfig(), semi=SemiConfig())


class Source(NamedTuple):
    """Where the pairs come from: a generated pool (env, seed, config, cache) or a JSONL file."""

    env: str | None
    pool_seed: int
    pool: PoolConfig | None
    cache_dir: str | None
    file: str | None


#: Data a remote runner shipped with the task (``Shared``), by source: used instead of reading the source.
_SHIPPED: dict[Source, object] = {}


@lru_cache(maxsize=2)
def _load(source: Source):
    if source in _SHIPPED:
        return _SHIPPED[source]
    if source.file is not None:
        return read_pairs(source.file)
    pool, _ = get_pool(source.env, source.pool_seed, source.pool or default_config(source.env), source.cache_dir)
    return pool


@lru_cache(maxsize=1)
def _split(source: Source, n: int, n_unl: int, seed: int, cfg: BenchConfig) -> Split:
    data = _load(source)
    if source.file is not None:
        pairs, trap, _ = data
        return file_split(pairs, trap, n, n_unl, seed, cfg.test_fraction, cfg.margin)
    return pool_split(data, n, n_unl, seed, cfg.test_fraction, cfg.eval_pairs, cfg.trap_fraction)


def _unlabeled(source: Source, split: Split, device: str) -> PairSet | object:
    """The split's unlabeled pairs; for a pool, as a PairSet over the pool's segments (no dense copy)."""
    if source.file is not None:
        return split.unlabeled
    pool = _load(source)
    segs = torch.as_tensor(np.concatenate([pool.obs, pool.actions], -1), device=device)  # (M, S, D)
    return PairSet(segs, split.index["unlabeled"], pool.rewards)


# ----- one fit and its metrics -----


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (scipy), NaN when either side is constant."""
    from scipy.stats import spearmanr

    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(spearmanr(a, b).statistic)


def evaluate(model: RewardEnsemble, split: Split, y: np.ndarray) -> dict[str, float]:
    """Held-out accuracy (all, trap twins, random pairs) against the oracle's ``y``, and return Spearman,
    all on the labeled window."""
    test, trap = split.test.window(split.margin), split.test_trap
    seg = split.test_segments.window(split.margin)
    n, h = seg.obs.shape[:2]
    pred = model.predict(seg.obs.reshape(n * h, -1), seg.actions.reshape(n * h, -1)).reshape(n, h).sum(1)
    return {
        "accuracy": model.accuracy(test, y),
        "trap_accuracy": model.accuracy(test.take(np.flatnonzero(trap)), y[trap]) if trap.any() else math.nan,
        "random_accuracy": model.accuracy(test.take(np.flatnonzero(~trap)), y[~trap]),
        "spearman": spearman(pred, seg.true_rewards.sum(1)),
        "test_pairs": len(y), "test_traps": int(trap.sum()),
    }  # fmt: skip


def family_config(env: str | None, cfg: BenchConfig) -> BenchConfig:
    """``cfg`` with its reward schedule filled in from the env family's (unless set explicitly)."""
    r = cfg.reward
    if r.reward_updates or r.reward_update_epochs or env is None:
        return cfg
    updates, epochs = reward_schedule(ENVS[env].family)
    return replace(cfg, reward=replace(r, reward_updates=updates, reward_update_epochs=epochs))


def _pebble_curve(model: RewardEnsemble, split: Split, y: np.ndarray, y_test: np.ndarray, seed: int,
                  rng: np.random.Generator, cfg: BenchConfig, updates: int) -> tuple[dict, list[dict]]:  # fmt: skip
    """pebble run to the longest multiple of ``updates`` in ``cfg.curve``, evaluated at every multiple."""
    marks = {max(1, round(f * updates)): f for f in cfg.curve} | {updates: 1.0}
    lab = split.labeled.window(split.margin)
    curve: list[dict] = []
    clock = {"train": 0.0, "since": time.perf_counter()}

    def on_update(step: int) -> None:
        if step not in marks:
            return
        clock["train"] += time.perf_counter() - clock["since"]
        curve.append({"labels": len(y), "seed": seed, "factor": marks[step], "updates": step,
                      "fit_s": clock["train"], "train_accuracy": model.accuracy(lab, y),
                      **evaluate(model, split, y_test)})  # fmt: skip
        clock["since"] = time.perf_counter()  # evaluating is not training

    info = train_reward("pebble", model, split.labeled, y, None, cfg.semi, rng, split.margin, max(marks),
                        on_update=on_update)  # fmt: skip
    return info, sorted(curve, key=lambda c: c["updates"])


ROW_METRICS = ("accuracy", "trap_accuracy", "random_accuracy", "spearman", "test_pairs", "test_traps")


def fit_task(source: Source, method: str, n: int, seed: int, cfg: BenchConfig, teacher: str,
             data: object = None) -> dict:  # fmt: skip
    """One fit: ``method`` at ``n`` labels and ``seed``; returns its results row (and pebble's curve).
    ``data``: the source's pool or pairs, shipped by a runner whose hosts may not have the source's files."""
    if data is not None and source not in _SHIPPED:
        _SHIPPED.clear()  # one sweep's data per worker process at a time
        _SHIPPED[source] = data
    torch.manual_seed(seed)
    n_unl = unlabeled_ratio_for(n, cfg.semi) * n
    split = _split(source, n, n_unl, seed, cfg)
    labeled = split.labeled.window(split.margin)
    y = make_teacher(teacher, seed).label(labeled)
    y_test = ScriptedTeacher(TeacherConfig(), seed).label(split.test.window(split.margin))
    # How right the labels were (a noisy teacher's actual noise): 1 - |y - oracle| over the labels given.
    given = ~np.isnan(y)
    y_true = ScriptedTeacher(TeacherConfig(), seed).label(labeled)
    label_accuracy = float(1 - np.abs(y[given] - y_true[given]).mean()) if given.any() else math.nan
    obs_dim, act_dim = split.labeled.left.obs.shape[-1], split.labeled.left.actions.shape[-1]
    device = resolve_device(cfg.device)
    model = RewardEnsemble(obs_dim, act_dim, cfg.reward, seed=seed, device=device)  # same initial weights for all
    updates = schedule_updates(int((~np.isnan(y)).sum()), cfg.reward)
    rng = np.random.default_rng([seed, 11])
    t0 = time.perf_counter()
    curve: list[dict] = []
    if method == "pebble" and updates is not None:
        info, curve = _pebble_curve(model, split, y, y_test, seed, rng, cfg, updates)
        at = next(c for c in curve if c["updates"] == updates)
        metrics, fit_s = {k: at[k] for k in ROW_METRICS}, at["fit_s"]
        info = {**info, "updates": updates, "train_accuracy": at["train_accuracy"]}
    else:
        info = train_reward(method, model, split.labeled, y, _unlabeled(source, split, device), cfg.semi, rng,
                            split.margin, updates)  # fmt: skip
        fit_s = time.perf_counter() - t0
        metrics = evaluate(model, split, y_test)
    teacher_fit = info.get("teacher_fit", {})
    row = {"method": method, "labels": n, "seed": seed, **metrics, "label_accuracy": label_accuracy,
           "unlabeled": len(split.unlabeled), "pseudo_labels": info.get("pseudo_labels", 0),
           "pseudo_label_accuracy": info.get("pseudo_label_accuracy", math.nan),
           "train_accuracy": info.get("train_accuracy", math.nan),
           "teacher_train_accuracy": teacher_fit.get("train_accuracy", math.nan),
           "updates": info.get("updates", 0) + teacher_fit.get("updates", 0), "fit_s": fit_s, "teacher": teacher,
           "near_duplicates_dropped": split.info.get("near_duplicates_dropped", 0)}  # fmt: skip
    return {"row": row, "curve": curve}


# ----- the benchmark -----

#: The peer knobs added after journals were committed (issue 24), at the values that reproduce the fits made before
#: them (bit for bit): a journal's fingerprint holds a knob only when it is set off that value, so the journals
#: written before the knobs stay valid and resumable, and any fit the knobs change is refused them.
_BEFORE_PEER_KNOBS = {k: v for k, v in PAPER_PEER.items() if k != "semi_peer_alpha"}


def journal_config(cfg: BenchConfig) -> dict:
    """``asdict(cfg)`` as a journal fingerprints it: the device, and peer knobs at :data:`_BEFORE_PEER_KNOBS`'
    values, left out."""
    out = asdict(cfg)
    del out["device"]  # where the fits ran, not what they were: a GPU slice resumes a CPU journal
    for key, value in _BEFORE_PEER_KNOBS.items():
        if getattr(cfg.semi, key) == value:
            del out["semi"][key]
    return out



def run_benchmark(env: str | None, labels: list[int], methods: list[str], seeds: list[int], out: str | Path,
                  cfg: BenchConfig = BenchConfig(), pool_file: str | Path | None = None, teacher: str = "oracle",
                  cache_dir: str | Path | None = None, show_progress: bool = True,
                  runner: Runner | None = None, report_only: bool = False,
                  fit_labels: Collection[int] | None = None,
                  baseline: Baseline | None = None) -> list[dict]:  # fmt: skip
    """Every method × budget × seed through ``runner``; writes the report (``learner/bench/report.py``;
    ``baseline``: another run's pebble it compares with, for a run without pebble).
    Each finished fit is journaled in ``out/fits.jsonl``: the same call again runs only the missing ones;
    ``report_only`` runs none and reports what the journal holds; ``fit_labels`` fits only those budgets
    now (a slice of a long sweep) while the report still covers every budget in the journal."""
    from tqdm import tqdm

    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown method {bad[0]!r}; valid: {', '.join(sorted(METHODS))}")
    make_teacher(teacher, 0)  # fail on a bad spec before any work
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if pool_file is not None:
        loaded = read_pairs(pool_file)  # validates every line before any fit
        pairs, _, file_env = loaded
        env = env or file_env
        data: tuple[list | None, str | Path | None] = (None, pool_file)
        about = f"file {pool_file} ({len(pairs)} pairs, margin {cfg.margin})"
        source = Source(env, 0, None, None, str(pool_file))
    else:
        if env is None:
            raise ValueError("give an env or a pool file")
        pool_cfg = cfg.pool or default_config(env)
        with tqdm(desc=f"pool {env} seed {cfg.pool_seed}", unit="step", disable=not show_progress) as bar:
            pool, hit = get_pool(env, cfg.pool_seed, pool_cfg, cache_dir, progress=bar.update)
        about = (f"pool {env} seed {cfg.pool_seed} ({'cached' if hit else 'built'} in {pool.meta['build_s']:.0f} s, "
                 f"{len(pool)} segments of {pool.obs.shape[1]} steps, margin {pool.margin}, "
                 f"{len(pool.trap_pairs)} twins)")  # fmt: skip
        source = Source(env, cfg.pool_seed, pool_cfg, None if cache_dir is None else str(cache_dir), None)
        data = ([pool.obs, pool.actions, pool.rewards, pool.group, pool.trap_pairs], None)
        loaded = pool
    cfg = family_config(env, cfg)
    log = FitLog(out, fingerprint(*data, {"config": journal_config(cfg), "teacher": teacher}))
    # Budget-major, then seed: consecutive tasks share a split (each worker caches the last one).
    keys = [(n, s, m) for n in labels for s in seeds for m in methods]
    # Fits in the journal (an earlier, stopped run of this command) are not run again.
    runner = runner or make_runner(0)
    # A runner on other hosts (Ray) gets the pool itself, once, instead of a path on this one.
    shipped = (Shared(loaded),) if getattr(runner, "ships_data", False) else ()
    tasks = [((n, s, m), fit_task, (source, m, n, s, cfg, teacher, *shipped)) for n, s, m in keys
             if (n, s, m) not in log.done and not report_only and (fit_labels is None or n in fit_labels)]  # fmt: skip
    rows = [log.done[k]["row"] for k in keys if k in log.done]
    curve = [c for k in keys if k in log.done for c in log.done[k]["curve"]]
    failures: list[str] = []
    # The bar counts this call's scope: a budget slice's bar ends at the slice, not at the whole sweep.
    scope = sum(1 for n, _, _ in keys if fit_labels is None or n in fit_labels)
    with tqdm(total=scope, initial=scope - len(tasks), desc="fits", unit="fit",
              disable=not show_progress) as bar:  # fmt: skip
        for (n, s, m), result in runner.run(tasks):
            if isinstance(result, Exception):
                failures.append(f"{m} at {n} labels, seed {s}: {type(result).__name__}: {result}")
                bar.write(f"failed: {failures[-1]}")
            else:
                log.add((n, s, m), result)
                rows.append(result["row"])
                curve += result["curve"]
                bar.set_postfix_str(f"{m}@{n} s{s} acc {result['row']['accuracy']:.3f}")
            bar.update(1)
    order = {k: i for i, k in enumerate(keys)}
    rows.sort(key=lambda r: order[(r["labels"], r["seed"], r["method"])] if (r["labels"], r["seed"], r["method"])
              in order else len(order))  # fmt: skip
    missing = len(keys) - len(rows) - len(failures)
    partial = f" — partial: {len(rows)} of {len(keys)} fits" if missing else ""
    write_outputs(rows, curve, out, title=f"{env}: {about}, teacher {teacher}{partial}", config=asdict(cfg),
                  failures=failures, baseline=baseline)
    if failures:
        raise RuntimeError(f"{len(failures)} of {len(tasks)} fits failed (the rest are in {out}); first: {failures[0]}")
    return rows


# ----- reward-learning cost (issue 3's speed targets) -----


def time_reward_learning(threads: int = 2, obs_dim: int = 24, act_dim: int = 6, seg_len: int = 50,
                         repeats: int = 2) -> dict[str, float]:  # fmt: skip
    """Seconds (best of ``repeats``) at the paper's sizes (3 × 256×3 MLPs): one epoch over 1,000
    labeled pairs, pseudo-labeling 10,000 unlabeled pairs, one SURF iteration (128 + 512 pairs)."""
    from learner.self_training import pseudo_label
    from learner.types import PairBatch, SegmentBatch

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)

    def pairs(n: int, h: int) -> PairBatch:
        def seg() -> SegmentBatch:
            return SegmentBatch(rng.standard_normal((n, h, obs_dim), dtype=np.float32),
                                rng.uniform(-1, 1, (n, h, act_dim)).astype(np.float32),
                                rng.standard_normal((n, h), dtype=np.float32), np.zeros(n, np.int64))  # fmt: skip
        return PairBatch(seg(), seg())

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    from learner.reward_model import pair_tensor

    cfg = SemiConfig()
    model = RewardEnsemble(obs_dim, act_dim, RewardConfig(), seed=0)
    lab = pairs(1000, seg_len)
    y = (rng.random(1000) < 0.5).astype(np.float32)
    useg = pair_tensor(pairs(10_000, seg_len))
    lab128, y128 = lab.take(np.arange(128)), y[:128]
    unl512 = pairs(512, seg_len + 2 * cfg.semi_crop_window)
    return {
        "threads": threads,
        "epoch_1000_labeled_s": best(lambda: model.fit(lab, y, rng, epochs=1, target_accuracy=math.inf)),
        "pseudo_label_10000_s": best(lambda: pseudo_label(model, useg, cfg, rng, augment_views=False)),
        "pseudo_label_10000_augmented_s": best(lambda: pseudo_label(model, useg, cfg, rng, augment_views=True)),
        "surf_iteration_128_512_s": best(lambda: train_reward("surf", model, lab128, y128, unl512, cfg, rng,
                                                              updates=1)),
    }  # fmt: skip
