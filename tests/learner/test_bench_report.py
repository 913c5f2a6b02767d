"""The benchmark report: a run without pebble joined with another run's pebble, seed by seed."""

from learner.bench.report import Baseline


def _row(method, labels, seed, acc, test_pairs=100):
    return {"method": method, "labels": labels, "seed": seed, "accuracy": acc, "test_pairs": test_pairs,
            "test_traps": 20}  # fmt: skip


def test_a_baseline_joins_its_pebble_on_this_runs_budgets_and_seeds_only():
    base = Baseline("main-x", "out/main/main-x",
                    [_row("pebble", 50, 0, 0.8), _row("pebble", 50, 1, 0.7), _row("pebble", 500, 0, 0.9),
                     _row("surf", 50, 0, 0.85), _row("pebble", 50, 2, 0.6)],
                    [{"labels": 50, "seed": 0}, {"labels": 500, "seed": 0}])  # fmt: skip
    mine = [_row("strapper", 50, 0, 0.82), _row("strapper", 50, 1, 0.75)]
    rows, curve, note = base.join(mine)
    assert [(r["method"], r["labels"], r["seed"]) for r in rows] == [("pebble", 50, 0), ("pebble", 50, 1)]
    assert curve == [{"labels": 50, "seed": 0}]
    assert note.startswith("pebble: the fits of run `main-x` (2 of its journal in out/main/main-x: the same pool")


def test_a_seed_split_differently_is_not_paired_and_the_table_says_so():
    base = Baseline("main-x", "d", [_row("pebble", 50, 0, 0.8), _row("pebble", 50, 1, 0.7, test_pairs=99)])
    rows, _, note = base.join([_row("surf", 50, 0, 0.8), _row("surf", 50, 1, 0.8)])
    assert [r["seed"] for r in rows] == [0]
    assert "Not paired (its held-out set differs from this run's): 50 labels seed 1." in note
    rows, _, note = Baseline("main-x", "d").join([_row("surf", 50, 0, 0.8)])
    assert rows == [] and note == "No pebble to pair with: run `main-x` has no fits for these budgets and seeds in d."
