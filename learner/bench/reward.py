"""`preflab bench reward`: label efficiency of reward learning alone, per method, budget and seed.

For each seed the pool (or a JSONL file of pairs) is split into train and held-out parts; for each
budget N, N labeled pairs come from a ScriptedTeacher and ``unlabeled_ratio_for(N)·N`` unlabeled
pairs from the train part; every method trains a fresh RewardEnsemble on the same data with
``learner.semi.train_reward``. Held-out metrics: preference accuracy against the oracle, accuracy on
the similarity-trap pairs alone, and the Spearman correlation of predicted vs true segment returns.
Writes ``results.csv`` (one row per method × budget × seed), ``table.md`` and ``accuracy.png``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from learner.bench.pairs_jsonl import read_pairs
from learner.bench.pool import Pool, PoolConfig, default_config, get_pool
from learner.config import RewardConfig, SemiConfig
from learner.reward_model import RewardEnsemble
from learner.semi import METHODS, pseudo_label, train_reward, unlabeled_ratio_for
from learner.teachers import ScriptedTeacher, TeacherConfig, make_teacher
from learner.types import PairBatch, SegmentBatch

COLUMNS = ("method", "labels", "seed", "accuracy", "trap_accuracy", "spearman", "random_accuracy",
           "unlabeled", "pseudo_labels", "train_accuracy", "epochs", "test_pairs", "test_traps",
           "fit_s", "teacher")  # fmt: skip
DEFAULT_METHODS = ("pebble", "pl", "cr", "fixmatch", "ns", "strapper")
#: Methods that fit a teacher and then 1 + semi_iterations models in one call (learner.semi._self_training).
SELF_TRAINING = ("ns", "strapper")


@dataclass(frozen=True)
class BenchConfig:
    """Settings of one reward benchmark; defaults finish one env, all methods, in ≲ 10 min on 2 cores."""

    reward: RewardConfig = field(default_factory=lambda: RewardConfig(
        reward_hidden_dim=32, reward_hidden_depth=2, reward_batch_size=64))
    """Reward nets: 3 members (paper); 32×2, batch 64 instead of 256×3, 128 so 72 fits take minutes on a CPU."""
    semi: SemiConfig = field(default_factory=lambda: SemiConfig(semi_mu=2))
    """SSL knobs (SURF / STRAPPER defaults but μ = 2, not 4, for time); ``semi_epochs`` comes from grad_steps."""
    pool: PoolConfig | None = None
    """How the generated pool is built; None: ``pool.default_config(env)`` (ignored with a JSONL file)."""
    grad_steps: int = 120
    """Minibatch updates per method and budget (split over teacher + student for ns/strapper):
    epochs = ceil(grad_steps / fits / batches per epoch). Accuracy still rises with more (see docs)."""
    trap_fraction: float = 0.1
    """Share of trap twins among labeled and unlabeled pairs (capped by the twins available)."""
    test_fraction: float = 0.2
    """Share of episodes (generated pool) or pairs (JSONL) held out for evaluation."""
    eval_pairs: int = 1000
    """Random held-out pairs (generated pool), plus every held-out trap twin."""
    threads: int = 1
    """torch threads; 1 is faster than 2 on this shared 2-core machine (intra-op threads spin when oversubscribed)."""


def quick_config() -> BenchConfig:
    """Tiny networks, few updates and a tiny pool: the whole benchmark in seconds (tests, smoke runs)."""
    return BenchConfig(
        reward=RewardConfig(reward_hidden_dim=16, reward_hidden_depth=1, reward_batch_size=32),
        pool=PoolConfig(episode_steps=150, episodes_per_behaviour=3, noise_levels=(0.0, 0.5), sac_steps=1100,
                        sac_checkpoints=2, env_seeds=2, trap_twins=24, twins_per_episode=4),
        grad_steps=8, eval_pairs=100, threads=1,
    )  # fmt: skip


class Split(NamedTuple):
    """One seed's data at one budget: labeled, unlabeled and held-out pairs."""

    labeled: PairBatch
    unlabeled: PairBatch
    test: PairBatch
    test_trap: np.ndarray  # (T,) bool: held-out pair is a similarity-trap twin
    test_segments: SegmentBatch  # held-out segments for the Spearman correlation
    index: dict[str, np.ndarray]  # which rows each split took (disjointness checks)


def _segments(pool: Pool, idx: np.ndarray) -> SegmentBatch:
    return SegmentBatch(pool.obs[idx], pool.actions[idx], pool.rewards[idx], idx.astype(np.int64),
                        successes=pool.successes[idx])  # fmt: skip


def _pairs(pool: Pool, ij: np.ndarray) -> PairBatch:
    return PairBatch(_segments(pool, ij[:, 0]), _segments(pool, ij[:, 1]))


def _random_pairs(rng: np.random.Generator, segs: np.ndarray, n: int, taken: set) -> np.ndarray:
    """``n`` distinct unordered pairs of different segments from ``segs``, none in ``taken``."""
    out: list[tuple[int, int]] = []
    limit = len(segs) * (len(segs) - 1) // 2 - len(taken)
    n = min(n, max(0, limit))
    while len(out) < n:
        i, j = rng.choice(segs, 2, replace=False)
        key = (min(i, j), max(i, j))
        if key not in taken:
            taken.add(key)
            out.append((int(i), int(j)))
    return np.asarray(out, np.int64).reshape(-1, 2)


def _mix(rng: np.random.Generator, segs: np.ndarray, traps: np.ndarray, n: int, frac: float, taken: set):
    """``n`` pairs: ``frac`` of them trap twins (while any are left in ``traps``), the rest random."""
    k = min(len(traps), int(round(frac * n)))
    ij = np.concatenate([traps[:k], _random_pairs(rng, segs, n - k, taken)])
    is_trap = np.arange(len(ij)) < k
    flip = rng.random(len(ij)) < 0.5  # trap originals are not always on the left
    ij[flip] = ij[flip, ::-1]
    order = rng.permutation(len(ij))
    return ij[order], is_trap[order], traps[k:]


def pool_split(pool: Pool, n_labeled: int, n_unlabeled: int, seed: int, cfg: BenchConfig) -> Split:
    """Episodes split train/held-out by ``seed``; labeled and unlabeled pairs drawn apart from train."""
    rng = np.random.default_rng([seed, 7])
    groups = rng.permutation(np.unique(pool.group))
    test_groups = groups[: max(1, int(round(cfg.test_fraction * len(groups))))]
    in_test = np.isin(pool.group, test_groups)
    train_segs, test_segs = np.flatnonzero(~in_test), np.flatnonzero(in_test)
    # Random pairs (and the Spearman set) use the rolled-out segments; twins appear in trap pairs only.
    regular = pool.source != list(pool.source_names).index("trap_twin")
    train_random, test_random = np.flatnonzero(~in_test & regular), np.flatnonzero(in_test & regular)
    trap_test = in_test[pool.trap_pairs[:, 0]] if len(pool.trap_pairs) else np.zeros(0, bool)
    train_traps = rng.permutation(pool.trap_pairs[~trap_test])
    test_traps = pool.trap_pairs[trap_test]
    taken: set = {(min(i, j), max(i, j)) for i, j in pool.trap_pairs}
    test_ij = np.concatenate([_random_pairs(rng, test_random, cfg.eval_pairs, taken), test_traps])
    test_trap = np.arange(len(test_ij)) >= len(test_ij) - len(test_traps)
    lab, _, rest = _mix(rng, train_random, train_traps, n_labeled, cfg.trap_fraction, taken)
    unl, _, _ = _mix(rng, train_random, rest, n_unlabeled, cfg.trap_fraction, taken)
    return Split(_pairs(pool, lab), _pairs(pool, unl), _pairs(pool, test_ij), test_trap,
                 _segments(pool, test_segs), {"labeled": lab, "unlabeled": unl, "test": test_ij,
                                              "train_segments": train_segs, "test_segments": test_segs})  # fmt: skip


def file_split(pairs: PairBatch, trap: np.ndarray, n_labeled: int, n_unlabeled: int, seed: int,
               cfg: BenchConfig) -> Split:  # fmt: skip
    """Pairs of a JSONL file split by ``seed``: held-out share first, then labeled, then unlabeled."""
    rng = np.random.default_rng([seed, 7])
    order = rng.permutation(len(pairs))
    n_test = max(1, int(round(cfg.test_fraction * len(pairs))))
    test, rest = order[:n_test], order[n_test:]
    if n_labeled > len(rest):
        raise ValueError(f"{n_labeled} labels asked for but only {len(rest)} non-held-out pairs in the file")
    lab, unl = rest[:n_labeled], rest[n_labeled : n_labeled + n_unlabeled]
    tp = pairs.take(test)
    segs = SegmentBatch(*(None if a is None else np.concatenate([a, b])
                          for a, b in zip(tp.left, tp.right, strict=True)))  # fmt: skip
    return Split(pairs.take(lab), pairs.take(unl), tp, trap[test], segs,
                 {"labeled": lab, "unlabeled": unl, "test": test})  # fmt: skip


# ----- one fit and its metrics -----


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (scipy), NaN when either side is constant."""
    from scipy.stats import spearmanr

    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(spearmanr(a, b).statistic)


def evaluate(model: RewardEnsemble, split: Split, oracle: ScriptedTeacher) -> dict[str, float]:
    """Held-out accuracy (all, trap twins, random pairs) against the oracle and return Spearman."""
    y = oracle.label(split.test)
    trap = split.test_trap
    seg = split.test_segments
    n, h = seg.obs.shape[:2]
    pred = model.predict(seg.obs.reshape(n * h, -1), seg.actions.reshape(n * h, -1)).reshape(n, h).sum(1)
    return {
        "accuracy": model.accuracy(split.test, y),
        "trap_accuracy": model.accuracy(split.test.take(np.flatnonzero(trap)), y[trap]) if trap.any() else math.nan,
        "random_accuracy": model.accuracy(split.test.take(np.flatnonzero(~trap)), y[~trap]),
        "spearman": spearman(pred, seg.true_rewards.sum(1)),
        "test_pairs": len(y), "test_traps": int(trap.sum()),
    }  # fmt: skip


def fit_one(method: str, split: Split, y: np.ndarray, seed: int, cfg: BenchConfig,
            obs_dim: int, act_dim: int) -> tuple[RewardEnsemble, dict]:  # fmt: skip
    """A fresh ensemble (same init per seed for every method) trained by ``method``.

    Every method gets ``grad_steps`` minibatch updates in all: self-training (ns, strapper) splits them
    between the teacher fit and its student fits, so no method wins by training longer.
    """
    batches = max(1, math.ceil(len(split.labeled) / cfg.reward.reward_batch_size))
    fits = 1 + cfg.semi.semi_iterations if method in SELF_TRAINING else 1
    semi = replace(cfg.semi, semi_epochs=max(1, math.ceil(cfg.grad_steps / fits / batches)))
    model = RewardEnsemble(obs_dim, act_dim, cfg.reward, seed=seed)
    info = train_reward(method, model, split.labeled, y, split.unlabeled, semi, np.random.default_rng([seed, 11]))
    return model, info


# ----- the benchmark -----


def run_benchmark(env: str | None, labels: list[int], methods: list[str], seeds: list[int], out: str | Path,
                  cfg: BenchConfig = BenchConfig(), pool_file: str | Path | None = None, teacher: str = "oracle",
                  cache_dir: str | Path | None = None, show_progress: bool = True) -> list[dict]:  # fmt: skip
    """Every method × budget × seed; writes results.csv, table.md and accuracy.png into ``out``."""
    from tqdm import tqdm

    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown method {bad[0]!r}; valid: {', '.join(sorted(METHODS))}")
    make_teacher(teacher, 0)  # fail on a bad spec before any work
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if pool_file is not None:
        pairs, trap, file_env = read_pairs(pool_file)
        source, env = f"file {pool_file}", env or file_env
        obs_dim, act_dim = pairs.left.obs.shape[-1], pairs.left.actions.shape[-1]
    else:
        if env is None:
            raise ValueError("give an env or a pool file")
        with tqdm(desc=f"pool {env}", unit="step", disable=not show_progress) as bar:
            pool, hit = get_pool(env, 0, cfg.pool or default_config(env), cache_dir, progress=bar.update)
        source = f"pool {env} ({'cached' if hit else 'built'}, {len(pool)} segments, {len(pool.trap_pairs)} twins)"
        obs_dim, act_dim = pool.obs.shape[-1], pool.actions.shape[-1]
    rows: list[dict] = []
    runs = [(s, n, m) for s in seeds for n in labels for m in methods]
    with tqdm(total=len(runs), desc="fits", unit="fit", disable=not show_progress) as bar:
        for seed in seeds:
            for n in labels:
                n_unl = unlabeled_ratio_for(n, cfg.semi) * n
                split = (file_split(pairs, trap, n, n_unl, seed, cfg) if pool_file is not None
                         else pool_split(pool, n, n_unl, seed, cfg))  # fmt: skip
                y = make_teacher(teacher, seed).label(split.labeled)
                oracle = ScriptedTeacher(TeacherConfig(), seed)
                for method in methods:
                    t0 = time.perf_counter()
                    model, info = fit_one(method, split, y, seed, cfg, obs_dim, act_dim)
                    fit_s = time.perf_counter() - t0
                    rows.append({
                        "method": method, "labels": len(split.labeled), "seed": seed,
                        **evaluate(model, split, oracle), "unlabeled": len(split.unlabeled),
                        "pseudo_labels": info.get("pseudo_labels", 0),
                        "train_accuracy": info.get("train_accuracy", math.nan), "epochs": info.get("epochs", 0),
                        "fit_s": fit_s, "teacher": teacher,
                    })  # fmt: skip
                    bar.set_postfix_str(f"{method}@{n} s{seed} acc {rows[-1]['accuracy']:.3f}")
                    bar.update(1)
    write_outputs(rows, out, title=f"{env}: {source}, teacher {teacher}")
    return rows


# ----- outputs -----


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fmt(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def summarise(rows: list[dict], key: str) -> dict[tuple[str, int], tuple[float, float, int]]:
    """(method, labels) -> (mean, std over seeds, seeds) of ``key``, NaNs left out."""
    out = {}
    for m, n in dict.fromkeys((r["method"], r["labels"]) for r in rows):
        v = np.array([r[key] for r in rows if r["method"] == m and r["labels"] == n], np.float64)
        v = v[~np.isnan(v)]
        out[(m, n)] = (float(v.mean()) if len(v) else math.nan, float(v.std()) if len(v) else math.nan, len(v))
    return out


def markdown_table(rows: list[dict], key: str) -> str:
    """Methods × budgets, cells ``mean ± std``; the best mean per budget in bold."""
    stats = summarise(rows, key)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    lines = ["| method | " + " | ".join(f"{n} labels" for n in budgets) + " |",
             "|---|" + "---|" * len(budgets)]  # fmt: skip
    best = {n: max((stats[(m, n)][0] for m in methods if not math.isnan(stats[(m, n)][0])), default=math.nan)
            for n in budgets}  # fmt: skip
    for m in methods:
        cells = []
        for n in budgets:
            mean, std, _ = stats[(m, n)]
            cell = "–" if math.isnan(mean) else f"{mean:.3f} ± {std:.3f}"
            cells.append(f"**{cell}**" if mean == best[n] else cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(rows: list[dict], out: Path, title: str = "") -> None:
    """``results.csv``, ``table.md`` and ``accuracy.png``, each written atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r.get(k, "")) for k in COLUMNS})
    _atomic_write_text(out / "results.csv", buf.getvalue())
    seeds = sorted({r["seed"] for r in rows})
    parts = [f"# Reward benchmark — {title}", "",
             f"Mean ± std over seeds {', '.join(map(str, seeds))}; held-out pairs labeled by the oracle.", ""]
    for key, name in (("accuracy", "Preference accuracy (held-out)"), ("trap_accuracy", "Accuracy on trap twins"),
                      ("spearman", "Spearman ρ, predicted vs true segment return")):  # fmt: skip
        parts += [f"## {name}", "", markdown_table(rows, key), ""]
    _atomic_write_text(out / "table.md", "\n".join(parts))
    plot_accuracy(rows, out / "accuracy.png", title)


def plot_accuracy(rows: list[dict], path: Path, title: str = "") -> None:
    """Accuracy and trap accuracy vs labels (log x), one line per method, ±std bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from learner.bench.plots import _save_atomic

    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
    panels = ((axes[0], "accuracy", "held-out accuracy"), (axes[1], "trap_accuracy", "trap-twin accuracy"))
    for ax, key, label in panels:
        stats = summarise(rows, key)
        for m in methods:
            mean = np.array([stats[(m, n)][0] for n in budgets])
            std = np.array([stats[(m, n)][1] for n in budgets])
            (line,) = ax.plot(budgets, mean, marker="o", lw=2, label=m)
            # An accuracy lives in [0, 1]; a wide std (one seed failing) must not draw a band beyond it.
            low, high = np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)
            ax.fill_between(budgets, low, high, color=line.get_color(), alpha=0.15)
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(budgets, [str(n) for n in budgets])
        ax.set_xlabel("labels")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right")
    fig.suptitle(title, fontsize=9)
    _save_atomic(fig, path)
    plt.close(fig)


# ----- reward-learning cost (the speed targets) -----


def time_reward_learning(threads: int = 2, obs_dim: int = 24, act_dim: int = 6, seg_len: int = 50,
                         repeats: int = 2) -> dict[str, float]:  # fmt: skip
    """Seconds (best of ``repeats``) at the paper's sizes (3 × 256×3 MLPs): one epoch over 1,000
    labeled pairs, pseudo-labeling 10,000 unlabeled pairs, one SURF iteration (128 + 512 pairs)."""
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)

    def pairs(n: int, h: int) -> PairBatch:
        def seg() -> SegmentBatch:
            return SegmentBatch(rng.standard_normal((n, h, obs_dim), dtype=np.float32),
                                rng.uniform(-1, 1, (n, h, act_dim)).astype(np.float32),
                                rng.standard_normal((n, h), dtype=np.float32), np.zeros(n, np.int64))  # fmt: skip
        return PairBatch(seg(), seg())

    def best(fn: Callable[[], object]) -> float:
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
    one = replace(cfg, semi_epochs=1)
    return {
        "threads": threads,
        "epoch_1000_labeled_s": best(lambda: model.fit(lab, y, rng, epochs=1, target_accuracy=math.inf)),
        "pseudo_label_10000_s": best(lambda: pseudo_label(model, useg, cfg, rng, augment=False)),
        "pseudo_label_10000_augmented_s": best(lambda: pseudo_label(model, useg, cfg, rng, augment=True)),
        "surf_iteration_128_512_s": best(lambda: train_reward("surf", model, lab128, y128, unl512, one, rng)),
    }


def config_dict(cfg: BenchConfig) -> dict:
    """The config as a plain dict (for logs)."""
    return asdict(cfg)
