"""Comparisons over seeds: bootstrap 95 % CIs of a statistic and of paired differences, and the tables.

Every method sees the same split, labels and initial weights at a given (budget, seed), so a
method is compared with the baseline seed by seed: the CI is of the mean of per-seed differences,
resampling seeds with replacement. A method "beats" the baseline only when that CI excludes 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

BOOTSTRAP = 10_000


def bootstrap_ci(v: np.ndarray, statistic: Callable[..., np.ndarray] = np.mean,
                 level: float = 0.95, rng: np.random.Generator | None = None,
                 n_boot: int = BOOTSTRAP) -> tuple[float, float, float]:  # fmt: skip
    """``statistic(v, axis)`` over seeds and its percentile-bootstrap CI, resampling seeds with
    replacement; NaNs are dropped, and one value has no CI."""
    v = np.asarray(v, np.float64)
    v = v[~np.isnan(v)]
    if len(v) == 0:
        return math.nan, math.nan, math.nan
    if len(v) == 1:
        return float(statistic(v, axis=0)), math.nan, math.nan
    rng = rng if rng is not None else np.random.default_rng(0)
    stats = statistic(v[rng.integers(0, len(v), size=(n_boot, len(v)))], axis=1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(statistic(v, axis=0)), float(lo), float(hi)


def paired_ci(a: np.ndarray, b: np.ndarray, level: float = 0.95, rng: np.random.Generator | None = None,
              n_boot: int = BOOTSTRAP) -> tuple[float, float, float]:  # fmt: skip
    """Mean of ``a - b`` over paired seeds and its percentile-bootstrap CI; NaN pairs are dropped."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return bootstrap_ci(d, np.mean, level, rng, n_boot)


def by_seed(rows: list[dict], method: str, labels: int, key: str) -> dict[int, float]:
    """seed -> ``key`` of ``method`` at ``labels``."""
    return {r["seed"]: float(r[key]) for r in rows if r["method"] == method and r["labels"] == labels}


def paired(rows: list[dict], method: str, base: str, labels: int, key: str) -> tuple[float, float, float, int]:
    """(mean diff, CI low, CI high, seeds) of ``method - base`` on the seeds both have."""
    a, b = by_seed(rows, method, labels, key), by_seed(rows, base, labels, key)
    seeds = sorted(set(a) & set(b))
    diff = paired_ci(np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds]))
    return (*diff, len(seeds))


def verdict(lo: float, hi: float) -> str:
    """``"beats"`` / ``"worse"`` when the CI excludes 0 on that side, else ``"tie"``."""
    if math.isnan(lo) or math.isnan(hi):
        return "n/a"
    return "beats" if lo > 0 else "worse" if hi < 0 else "tie"


def markdown_table(rows: list[dict], key: str, base: str = "pebble") -> str:
    """Methods × budgets; a cell is the mean, and for other methods Δ vs ``base`` with its 95 % CI.

    A Δ whose CI excludes 0 is bold (above the baseline) or marked ▼ (below it).
    """
    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    lines = ["| method | " + " | ".join(f"{n} labels" for n in budgets) + " |", "|---|" + "---|" * len(budgets)]
    for m in methods:
        cells = []
        for n in budgets:
            v = np.array(list(by_seed(rows, m, n, key).values()), np.float64)
            v = v[~np.isnan(v)]
            if not len(v):
                cells.append("–")
                continue
            cell = f"{v.mean():.3f}"
            if m != base and by_seed(rows, base, n, key):
                d, lo, hi, _ = paired(rows, m, base, n, key)
                ci = f"Δ {d:+.3f} [{lo:+.3f}, {hi:+.3f}]" if not math.isnan(lo) else f"Δ {d:+.3f}"
                mark = verdict(lo, hi)
                cell += " " + (f"**{ci}**" if mark == "beats" else f"{ci} ▼" if mark == "worse" else ci)
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summarise(rows: list[dict], key: str) -> dict[tuple[str, int], tuple[float, float, int]]:
    """(method, labels) -> (mean, std over seeds, seeds) of ``key``, NaNs (and rows without it) left out."""
    out = {}
    for m, n in dict.fromkeys((r["method"], r["labels"]) for r in rows):
        v = np.array([r.get(key, math.nan) for r in rows if r["method"] == m and r["labels"] == n], np.float64)
        v = v[~np.isnan(v)]
        out[(m, n)] = (float(v.mean()) if len(v) else math.nan, float(v.std()) if len(v) else math.nan, len(v))
    return out


def mean_ci(v: np.ndarray, rng: np.random.Generator | None = None) -> tuple[float, float, float]:
    """Mean and percentile-bootstrap 95 % CI of ``v`` over seeds (for bands in plots)."""
    return bootstrap_ci(v, np.mean, rng=rng)
