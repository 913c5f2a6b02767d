"""The reward benchmark's outputs: results.csv, curve.csv, table.md, accuracy.png, updates.png.

``table.md`` shows each method's mean and, against ``pebble``, the paired difference with its
bootstrap 95 % CI (``learner/bench/stats.py``); what each method did (distinct pseudo-labels kept,
their accuracy against the oracle, train accuracy, updates, seconds); and the two fairness checks of
self-training against pebble: pebble given the same number of updates (twice the schedule: teacher +
student) and pebble given the same wall-clock time (read off its accuracy-vs-updates curve). A run
without pebble of its own (an ablation row) is reported against another run's pebble (a ``Baseline``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from learner.bench.stats import by_seed, markdown_table, mean_ci, paired, summarise, verdict

COLUMNS = ("method", "labels", "seed", "accuracy", "trap_accuracy", "random_accuracy", "spearman", "unlabeled",
           "pseudo_labels", "pseudo_label_accuracy", "train_accuracy", "teacher_train_accuracy", "updates",
           "fit_s", "test_pairs", "test_traps", "near_duplicates_dropped", "teacher", "label_accuracy")  # fmt: skip
CURVE_COLUMNS = ("labels", "seed", "factor", "updates", "fit_s", "train_accuracy", "accuracy", "trap_accuracy")
SELF_TRAINING = ("ns", "strapper", "strapper-paper")


@dataclass(frozen=True)
class Baseline:
    """Another run's pebble fits, on the same pool, split and seeds, that a run without pebble pairs with."""

    name: str
    where: str
    rows: list[dict] = field(default_factory=list)
    curve: list[dict] = field(default_factory=list)

    def join(self, rows: list[dict]) -> tuple[list[dict], list[dict], str]:
        """(pebble rows, pebble curve points, a note for the table) for the budgets and seeds of ``rows``.
        A seed whose held-out set differs in size from this run's is not paired (another split)."""
        mine = {(r["labels"], r["seed"]): (r.get("test_pairs"), r.get("test_traps")) for r in rows}
        base = [r for r in self.rows if r["method"] == "pebble" and (r["labels"], r["seed"]) in mine]
        bad = sorted({(r["labels"], r["seed"]) for r in base
                      if (r.get("test_pairs"), r.get("test_traps")) != mine[(r["labels"], r["seed"])]})  # fmt: skip
        base = [r for r in base if (r["labels"], r["seed"]) not in bad]
        keep = {(r["labels"], r["seed"]) for r in base}
        curve = [c for c in self.curve if (c["labels"], c["seed"]) in keep]
        note = (f"pebble: the fits of run `{self.name}` ({len(base)} of its journal in {self.where}: the same "
                "pool, split, seeds and reward schedule), paired with this run's seed by seed; its seconds were "
                "measured in that run's sitting.")  # fmt: skip
        if not base:
            note = f"No pebble to pair with: run `{self.name}` has no fits for these budgets and seeds in {self.where}."
        if bad:
            where = ", ".join(f"{n} labels seed {s}" for n, s in bad)
            note += f" Not paired (its held-out set differs from this run's): {where}."
        return base, curve, note


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file and a rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fmt(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _csv(rows: list[dict], columns: tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r.get(k, "")) for k in columns})
    return buf.getvalue()


def _mean_table(rows: list[dict], keys: list[tuple[str, str, str]]) -> str:
    """Method × budget cells of several means (``key``, label, format)."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    head = "| method | " + " | ".join(f"{n} labels" for n in budgets) + " |"
    lines = [head, "|---|" + "---|" * len(budgets)]
    stats = {k: summarise(rows, k) for k, _, _ in keys}
    for m in methods:
        cells = []
        for n in budgets:
            if (m, n) not in stats[keys[0][0]]:  # a slice not run yet for this method
                cells.append("–")
                continue
            parts = []
            for k, label, fmt in keys:
                v = stats[k][(m, n)][0]
                parts.append(f"{label} {'–' if math.isnan(v) else format(v, fmt)}")
            cells.append(", ".join(parts))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pebble_at(curve: list[dict], labels: int, seed: int, factor: float | None = None,
              seconds: float | None = None) -> float:  # fmt: skip
    """pebble's held-out accuracy at a multiple of the schedule, or after at most ``seconds`` of training."""
    pts = sorted((c for c in curve if c["labels"] == labels and c["seed"] == seed), key=lambda c: c["updates"])
    if factor is not None:
        hit = [c["accuracy"] for c in pts if c["factor"] == factor]
        return hit[0] if hit else math.nan
    within = [c for c in pts if c["fit_s"] <= seconds]
    return within[-1]["accuracy"] if within else math.nan


def fairness_table(rows: list[dict], curve: list[dict]) -> str:
    """Self-training minus pebble at equal updates (2× schedule) and at equal wall-clock time, with CIs."""
    budgets = sorted({r["labels"] for r in rows})
    lines = ["| method | comparison | " + " | ".join(f"{n} labels" for n in budgets) + " |",
             "|---|---|" + "---|" * len(budgets)]  # fmt: skip
    for m in [m for m in SELF_TRAINING if any(r["method"] == m for r in rows)]:
        for name, how in (("pebble at equal updates (2× schedule)", "updates"), ("pebble at equal wall clock", "time")):
            cells = []
            for n in budgets:
                mine = {r["seed"]: r for r in rows if r["method"] == m and r["labels"] == n}
                base = {s: pebble_at(curve, n, s, factor=2.0) if how == "updates" else
                        pebble_at(curve, n, s, seconds=r["fit_s"]) for s, r in mine.items()}  # fmt: skip
                fake = [{"method": m, "labels": n, "seed": s, "accuracy": r["accuracy"]} for s, r in mine.items()]
                fake += [{"method": "base", "labels": n, "seed": s, "accuracy": v} for s, v in base.items()]
                d, lo, hi, k = paired(fake, m, "base", n, "accuracy")
                cells.append("–" if math.isnan(d) else f"Δ {d:+.3f} [{lo:+.3f}, {hi:+.3f}] {verdict(lo, hi)}")
            lines.append(f"| {m} | vs {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def half_labels_table(rows: list[dict]) -> str:
    """Each method at N labels minus pebble at 2N (or the nearest budget ≥ 2N), paired by seed: the paper's
    label-efficiency claim. A seed's held-out pairs do not depend on the budget, so seeds pair across budgets."""
    budgets = sorted({r["labels"] for r in rows})
    targets = {n: next((b for b in budgets if b >= 2 * n), None) for n in budgets}
    cols = [n for n in budgets if targets[n] is not None]
    if not cols or not any(r["method"] == "pebble" for r in rows):
        return ""
    lines = ["| method | " + " | ".join(f"{n} vs pebble at {targets[n]}" for n in cols) + " |",
             "|---|" + "---|" * len(cols)]  # fmt: skip
    for m in [m for m in dict.fromkeys(r["method"] for r in rows) if m != "pebble"]:
        cells = []
        for n in cols:
            mine = by_seed(rows, m, n, "accuracy")
            base = by_seed(rows, "pebble", targets[n], "accuracy")
            fake = [{"method": "x", "labels": 0, "seed": s, "accuracy": v} for s, v in mine.items()]
            fake += [{"method": "base", "labels": 0, "seed": s, "accuracy": v} for s, v in base.items()]
            d, lo, hi, k = paired(fake, "x", "base", 0, "accuracy")
            cells.append("–" if math.isnan(d) else f"Δ {d:+.3f} [{lo:+.3f}, {hi:+.3f}] {verdict(lo, hi)}".rstrip())
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(rows: list[dict], curve: list[dict], out: Path, title: str = "", config: dict | None = None,
                  failures: list[str] | None = None, baseline: Baseline | None = None) -> None:  # fmt: skip
    """Every output file, each written atomically. ``baseline``: the pebble the tables and plots compare with
    when the run has none of its own (results.csv and curve.csv keep this run's fits only)."""
    atomic_write_text(out / "results.csv", _csv(rows, COLUMNS))
    atomic_write_text(out / "curve.csv", _csv(curve, CURVE_COLUMNS))
    if config is not None:
        atomic_write_text(out / "config.json", json.dumps(config, indent=2, default=str))
    own_curve, note = curve, ""
    if baseline is not None:
        base_rows, base_curve, note = baseline.join(rows)
        rows, curve = base_rows + rows, base_curve + curve
    seeds = sorted({r["seed"] for r in rows})
    parts = [f"# Reward benchmark — {title}", "",
             f"Seeds {', '.join(map(str, seeds))} (paired: the same split, labels and initial weights per seed). "
             "Cells: mean over seeds; Δ = paired difference to pebble with its bootstrap 95 % CI, **bold** when "
             "the CI is above 0, ▼ when below; otherwise a tie.", ""]  # fmt: skip
    if note:
        parts += [note, ""]
    for key, name in (("accuracy", "Preference accuracy (held-out)"), ("trap_accuracy", "Accuracy on trap twins"),
                      ("spearman", "Spearman ρ, predicted vs true segment return")):  # fmt: skip
        parts += [f"## {name}", "", markdown_table(rows, key), ""]
    # A scripted teacher other than the oracle: how right its labels were is part of what each fit saw.
    noisy = any(r.get("teacher", "oracle") != "oracle" for r in rows)
    did = [("label_accuracy", "labels right", ".3f")] if noisy else []
    right = "labels right: the teacher's labels' agreement with the oracle (an equal label counts ½); "
    parts += ["## What each fit did", "",
              (right if noisy else "")
              + "pl: distinct unlabeled pairs kept (confidence ≥ τ at least once, or in the teacher's round), "
              "pl acc: their agreement with the oracle; train: accuracy on the labels after the last update "
              "(teacher's for ns/strapper in the next table); upd: minibatch updates (teacher + student); s: seconds.",
              "", _mean_table(rows, [("pseudo_labels", "pl", ".0f"), ("pseudo_label_accuracy", "pl acc", ".3f"),
                                     ("train_accuracy", "train", ".3f"), ("updates", "upd", ".0f"),
                                     ("fit_s", "s", ".1f"), *did]), "",
              "Lowest train accuracy over seeds (students; teachers for ns/strapper):", "",
              _min_table(rows), ""]  # fmt: skip
    half = half_labels_table(rows)
    if half:
        parts += ["## With half the labels: each method at N against pebble at 2N", "",
                  "Where the run has no 2N budget, the next one above it (each column names pebble's). "
                  "worse: the CI is below 0, the method needs more than pebble's labels there; tie: it matches "
                  "pebble with those labels (within the noise); beats: better than pebble with them.",
                  "", half, ""]  # fmt: skip
    if curve:
        parts += ["## Self-training against pebble given as much training", "", fairness_table(rows, curve), ""]
    if failures:
        parts += ["## Failed fits", "", *[f"- {f}" for f in failures], ""]
    atomic_write_text(out / "table.md", "\n".join(parts))
    plot_accuracy(rows, out / "accuracy.png", title)
    if own_curve:  # a baseline's curve is plotted in its own run
        plot_updates(own_curve, out / "updates.png", title)


def _min_table(rows: list[dict]) -> str:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    lines = ["| method | " + " | ".join(f"{n} labels" for n in budgets) + " |", "|---|" + "---|" * len(budgets)]
    for m in methods:
        cells = []
        for n in budgets:
            s = np.array(list(by_seed(rows, m, n, "train_accuracy").values()))
            t = np.array(list(by_seed(rows, m, n, "teacher_train_accuracy").values()))
            cell = "–" if not len(s) or np.isnan(s).all() else f"{np.nanmin(s):.3f}"
            if len(t) and not np.isnan(t).all():
                cell += f" (teacher {np.nanmin(t):.3f})"
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_accuracy(rows: list[dict], path: Path, title: str = "") -> None:
    """Accuracy and trap accuracy vs labels (log x), one line per method, bootstrap 95 % CI bands."""
    from learner.bench.plots import _save_atomic

    plt = _axes()
    methods = list(dict.fromkeys(r["method"] for r in rows))
    budgets = sorted({r["labels"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
    panels = ((axes[0], "accuracy", "held-out accuracy"), (axes[1], "trap_accuracy", "trap-twin accuracy"))
    for ax, key, label in panels:
        for m in methods:
            stats = [mean_ci(np.array([v for v in by_seed(rows, m, n, key).values() if not math.isnan(v)]))
                     for n in budgets]  # fmt: skip
            mean, lo, hi = (np.array(x) for x in zip(*stats))
            (line,) = ax.plot(budgets, mean, marker="o", lw=2, label=m)
            ax.fill_between(budgets, np.clip(lo, 0, 1), np.clip(hi, 0, 1), color=line.get_color(), alpha=0.15)
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(budgets, [str(n) for n in budgets])
        ax.set_xlabel("labels")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title, fontsize=8)
    _save_atomic(fig, path)
    plt.close(fig)


def plot_updates(curve: list[dict], path: Path, title: str = "") -> None:
    """pebble's held-out (solid) and train (dashed) accuracy vs updates per fit, one colour per budget."""
    from learner.bench.plots import _save_atomic

    plt = _axes()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for n in sorted({c["labels"] for c in curve}):
        pts = [c for c in curve if c["labels"] == n]
        ups = sorted({c["updates"] for c in pts})
        stats = [mean_ci(np.array([c["accuracy"] for c in pts if c["updates"] == u])) for u in ups]
        mean, lo, hi = (np.array(x) for x in zip(*stats))
        train = [np.mean([c["train_accuracy"] for c in pts if c["updates"] == u]) for u in ups]
        (line,) = ax.plot(ups, mean, marker="o", lw=2, label=f"{n} labels")
        ax.fill_between(ups, np.clip(lo, 0, 1), np.clip(hi, 0, 1), color=line.get_color(), alpha=0.15)
        ax.plot(ups, train, ls="--", lw=1, color=line.get_color())
        sched = [c["updates"] for c in pts if c["factor"] == 1.0]
        if sched:
            ax.axvline(np.median(sched), color=line.get_color(), lw=0.8, alpha=0.5)
    ax.set_xscale("log")
    # Plain numbers at 1, 2, 5 × 10^k: log axes' default minor labels (2×10², 3×10², ...) run into each other.
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.0f}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("minibatch updates per fit (vertical lines: the schedule)")
    ax.set_ylabel("pebble accuracy (solid held-out, dashed train)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=8)
    _save_atomic(fig, path)
    plt.close(fig)
