"""Paired statistics of the benchmarks: bootstrap CIs of paired differences and the verdicts."""

import math

import numpy as np
import pytest

from learner.bench.stats import markdown_table, paired, paired_ci, verdict


def test_paired_ci_of_a_constant_difference_is_that_difference():
    a = np.array([0.8, 0.7, 0.9, 0.6])
    d, lo, hi = paired_ci(a + 0.05, a)
    assert d == pytest.approx(0.05) and lo == pytest.approx(0.05) and hi == pytest.approx(0.05)
    assert verdict(lo, hi) == "beats" and verdict(-hi, -lo) == "worse"


def test_paired_ci_pairs_by_seed_not_by_pool():
    # Seeds differ a lot from each other, the method adds +0.01 on every one: paired, that is a clear win.
    base = np.array([0.60, 0.95, 0.70, 0.85, 0.75, 0.90, 0.65, 0.80, 0.72, 0.88])
    d, lo, hi = paired_ci(base + 0.01 + np.linspace(-0.002, 0.002, 10), base)
    assert lo > 0 and d == pytest.approx(0.01)
    # A difference that flips sign from seed to seed is a tie.
    d, lo, hi = paired_ci(base + np.array([0.02, -0.02] * 5), base)
    assert lo < 0 < hi and verdict(lo, hi) == "tie"


def test_paired_ci_edge_cases():
    assert all(math.isnan(v) for v in paired_ci(np.array([]), np.array([])))
    d, lo, hi = paired_ci(np.array([0.9]), np.array([0.8]))
    assert d == pytest.approx(0.1) and math.isnan(lo) and verdict(lo, hi) == "n/a"
    d, _, _ = paired_ci(np.array([0.9, np.nan, 0.7]), np.array([0.8, 0.5, 0.6]))
    assert d == pytest.approx(0.1)  # the NaN pair is dropped, not the whole comparison


def test_table_marks_only_wins_outside_the_noise():
    rows = []
    for s in range(10):
        base = 0.7 + 0.02 * s
        rows += [{"method": "pebble", "labels": 50, "seed": s, "accuracy": base},
                 {"method": "good", "labels": 50, "seed": s, "accuracy": base + 0.03},
                 {"method": "bad", "labels": 50, "seed": s, "accuracy": base - 0.03},
                 {"method": "noisy", "labels": 50, "seed": s, "accuracy": base + (0.03 if s % 2 else -0.03)}]
    table = markdown_table(rows, "accuracy")
    lines = {line.split("|")[1].strip(): line for line in table.splitlines()[2:]}
    assert "**Δ +0.030 [+0.030, +0.030]**" in lines["good"]
    assert "▼" in lines["bad"] and "**" not in lines["bad"]
    assert "**" not in lines["noisy"] and "▼" not in lines["noisy"]
    assert paired(rows, "noisy", "pebble", 50, "accuracy")[3] == 10


def test_half_labels_table_pairs_each_method_at_n_with_pebble_at_2n():
    from learner.bench.report import half_labels_table

    rows = []
    for seed in range(6):
        rows += [{"method": "pebble", "labels": 50, "seed": seed, "accuracy": 0.70},
                 {"method": "pebble", "labels": 100, "seed": seed, "accuracy": 0.80 + 0.01 * seed},
                 {"method": "pebble", "labels": 200, "seed": seed, "accuracy": 0.85},
                 {"method": "good", "labels": 50, "seed": seed, "accuracy": 0.90 + 0.01 * seed},
                 {"method": "good", "labels": 100, "seed": seed, "accuracy": 0.75},
                 {"method": "good", "labels": 200, "seed": seed, "accuracy": 0.86}]
    table = half_labels_table(rows)
    head, _, good = table.splitlines()
    assert "50 vs pebble at 100" in head and "100 vs pebble at 200" in head and "200 vs" not in head
    cells = [c.strip() for c in good.split("|")[2:-1]]
    assert cells[0].startswith("Δ +0.100") and cells[0].endswith("beats")  # 0.90+s vs 0.80+s: exactly +0.1
    assert cells[1].startswith("Δ -0.100") and cells[1].endswith("worse")
    assert half_labels_table([r for r in rows if r["method"] != "pebble"]) == ""


def test_report_of_a_sliced_journal_leaves_missing_cells_empty(tmp_path):
    # Budget-major slices: pebble has run every budget, ns only the first. Every table still renders.
    from learner.bench.report import write_outputs

    rows, curve = [], []
    for s in range(4):
        for n in (50, 100):
            rows.append({"method": "pebble", "labels": n, "seed": s, "accuracy": 0.8 + n / 1000, "trap_accuracy": 0.9,
                         "spearman": 0.7, "pseudo_labels": 0, "pseudo_label_accuracy": math.nan,
                         "train_accuracy": 1.0, "teacher_train_accuracy": math.nan, "updates": 800, "fit_s": 2.0})
            curve += [{"labels": n, "seed": s, "factor": f, "updates": int(800 * f), "fit_s": 2.0 * f,
                       "accuracy": 0.8 + n / 1000, "train_accuracy": 1.0} for f in (1.0, 2.0)]  # fmt: skip
        rows.append({**rows[-2], "method": "ns", "accuracy": 0.9, "pseudo_labels": 300, "pseudo_label_accuracy": 0.9,
                     "teacher_train_accuracy": 1.0, "updates": 1600, "fit_s": 3.0})  # fmt: skip
    write_outputs(rows, curve, tmp_path, title="sliced")
    table = (tmp_path / "table.md").read_text()
    assert "| ns | 0.900 **Δ +0.050 [+0.050, +0.050]** | – |" in table
    assert "| ns | pl 300, pl acc 0.900, train 1.000, upd 1600, s 3.0 | – |" in table
    assert "| ns | Δ +0.000 [+0.000, +0.000] tie |" in table  # ns at 50 against pebble at 100
    assert (tmp_path / "accuracy.png").stat().st_size > 0
