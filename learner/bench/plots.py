"""Plots for benchmarks: training curves (one line per seed plus the mean) and evaluation curves with CI bands."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np


def _save_atomic(fig, path: Path) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)


def plot_curves(records: list[dict], path: str | Path, title: str = "", key: str = "episode_return") -> None:
    """``key`` of episode records (true return, or success for Meta-World) vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = [r for r in records if r.get("event") == "episode"]
    runs: dict[str, dict[int, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in episodes:
        runs[r["method"]][r["seed"]].append((r["env_step"], r[key]))
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ci, (method, seeds) in enumerate(sorted(runs.items())):
        color = colors[ci % len(colors)]
        grid = None
        curves = []
        for pts in seeds.values():
            x, y = np.array(pts).T
            ax.plot(x, y, color=color, alpha=0.3, lw=1)
            curves.append((x, y))
            grid = x if grid is None or len(x) < len(grid) else grid
        if grid is not None:
            mean = np.mean([np.interp(grid, x, y) for x, y in curves], axis=0)
            ax.plot(grid, mean, color=color, lw=2.2, label=f"{method} (mean of {len(curves)})")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success" if key == "success" else "true episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # a run shorter than one episode has no curve to label
        ax.legend(loc="upper left")
    _save_atomic(fig, Path(path))
    plt.close(fig)


def _eval_curves(records: list[dict], key: str) -> dict[str, dict[int, dict[int, float]]]:
    """method -> seed -> env step -> ``key`` of the ``eval`` records."""
    out: dict[str, dict[int, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    for r in records:
        if r.get("event") == "eval" and r.get(key) is not None:
            out[r["method"]][r["seed"]][r["env_step"]] = r[key]
    return out


def plot_eval(records: list[dict], path: str | Path, title: str = "", success: bool = False) -> None:
    """Evaluation return (and success rate) vs env steps: per method the mean over seeds with a shaded
    percentile-bootstrap 95 % CI over seeds (no band for one seed), at the steps every seed evaluated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from learner.bench.stats import mean_ci

    episodes = sorted({r["episodes"] for r in records if r.get("event") == "eval"})
    n_eps = "/".join(map(str, episodes)) or "?"
    panels = [("return", f"evaluation return (true reward, mean of {n_eps} episodes)")]
    if success:
        panels.append(("success", f"success rate (any step, {n_eps} episodes)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(7 * len(panels), 4.2), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, ylabel) in zip(axes[0], panels):
        for ci, (method, seeds) in enumerate(sorted(_eval_curves(records, key).items())):
            steps = sorted(set.intersection(*(set(c) for c in seeds.values())))
            if not steps:
                continue
            band = np.array([mean_ci(np.array([c[s] for c in seeds.values()])) for s in steps])  # (S, 3)
            color = colors[ci % len(colors)]
            ax.plot(steps, band[:, 0], color=color, lw=2, marker="o", ms=3,
                    label=f"{method} (mean of {len(seeds)} seeds)")  # fmt: skip
            if len(seeds) > 1:
                ax.fill_between(steps, band[:, 1], band[:, 2], color=color, alpha=0.2, lw=0)
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        if key == "success":
            ax.set_ylim(-0.03, 1.03)  # a rate: the whole range, also when every evaluation failed
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no eval records (evaluation off): an empty, labeled frame
            ax.legend(loc="upper left")
    fig.suptitle(f"{title}\nshaded: bootstrap 95 % CI over seeds" if title else "shaded: bootstrap 95 % CI over seeds")
    _save_atomic(fig, Path(path))
    plt.close(fig)
