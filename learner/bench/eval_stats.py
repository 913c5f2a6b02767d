"""Evaluation curves in `bench loop`'s summary: per run AUC and final scores; per method mean, IQM, Δ vs pebble.

A run's curve is its ``eval`` records (learner.evaluate). Across seeds every number comes with a
percentile-bootstrap 95 % CI over seeds (learner.bench.stats), and a method is compared with the
baseline seed by seed, as the reward benchmark does.
"""

from __future__ import annotations

import math

import numpy as np

from learner.bench.stats import bootstrap_ci, paired_ci, verdict

#: Per-run scores compared across seeds: the final evaluation's, and the area under the curve.
METRICS = ("final_return", "final_success", "auc", "auc_success")
_CURVE_KEYS = ("env_step", "labels_used", "return", "return_std", "success", "episodes")


def iqm(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean as rliable's ``aggregate_iqm`` (``scipy.stats.trim_mean(v, 0.25)``): the mean
    after dropping ``int(n / 4)`` of the lowest and of the highest values along ``axis``."""
    v = np.sort(np.asarray(v, np.float64), axis=axis)
    n = v.shape[axis]
    k = int(0.25 * n)
    return np.take(v, np.arange(k, n - k), axis=axis).mean(axis=axis)


def auc(steps: np.ndarray, values: np.ndarray) -> float:
    """Area under the curve over [first, last] step by the trapezoid rule, divided by that span: the
    curve's mean height, in the values' units; a single point is its own value."""
    x, y = np.asarray(steps, np.float64), np.asarray(values, np.float64)
    if len(x) == 1:
        return float(y[0])
    return float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x)) / (x[-1] - x[0]))


def run_eval(evals: list[dict]) -> dict:
    """A run's evaluation fields in summary.json from its ``eval`` records, oldest first."""
    curve = [{k: e[k] for k in _CURVE_KEYS if k in e} for e in evals]
    if not curve:
        return {"eval": [], "final_eval": None, "final_return": None, "final_success": None, "auc": None}
    final = curve[-1]
    steps = [e["env_step"] for e in curve]
    out = {"eval": curve, "final_eval": final, "final_return": final["return"],
           "final_success": final.get("success"), "auc": auc(steps, [e["return"] for e in curve])}  # fmt: skip
    if "success" in final:
        out["auc_success"] = auc(steps, [e["success"] for e in curve])
    return out


def _num(x: float) -> float | None:
    return None if math.isnan(x) else x


def aggregate(values: np.ndarray, rng_seed: int = 0) -> dict:
    """Mean and IQM over seeds, each with its bootstrap 95 % CI (None where one seed gives none)."""
    mean, mlo, mhi = bootstrap_ci(values, np.mean, rng=np.random.default_rng(rng_seed))
    mid, ilo, ihi = bootstrap_ci(values, iqm, rng=np.random.default_rng(rng_seed))
    return {"mean": _num(mean), "mean_ci": [_num(mlo), _num(mhi)], "iqm": _num(mid), "iqm_ci": [_num(ilo), _num(ihi)],
            "seeds": int(np.sum(~np.isnan(np.asarray(values, np.float64))))}  # fmt: skip


def _by_seed(runs: list[dict], method: str, key: str) -> dict[int, float]:
    return {r["seed"]: float(r[key]) for r in runs if r["method"] == method and r.get(key) is not None}


def method_stats(runs: list[dict], base: str = "pebble") -> dict[str, dict]:
    """method -> {metric: mean/IQM with CIs over seeds, "vs_<base>": {metric: Δ paired by seed, CI, verdict}}."""
    out: dict[str, dict] = {}
    for m in dict.fromkeys(r["method"] for r in runs):
        stats: dict = {}
        for key in METRICS:
            seeds = _by_seed(runs, m, key)
            if seeds:
                stats[key] = aggregate(np.array(list(seeds.values())))
        if m != base and any(r["method"] == base for r in runs):
            diffs = {}
            for key in stats:
                a, b = _by_seed(runs, m, key), _by_seed(runs, base, key)
                common = sorted(set(a) & set(b))
                if common:
                    d, lo, hi = paired_ci(np.array([a[s] for s in common]), np.array([b[s] for s in common]))
                    diffs[key] = {"diff": d, "ci": [_num(lo), _num(hi)], "seeds": len(common),
                                  "verdict": verdict(lo, hi)}  # fmt: skip
            stats[f"vs_{base}"] = diffs
        out[m] = stats
    return out
