"""Plots for benchmarks: learning curves (one line per seed plus the mean, per method)."""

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
    ax.legend(loc="upper left")
    _save_atomic(fig, Path(path))
    plt.close(fig)
