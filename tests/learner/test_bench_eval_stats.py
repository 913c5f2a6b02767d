"""Evaluation statistics of `bench loop`: IQM, AUC, bootstrap CIs over seeds, Δ vs pebble by seed."""

import math

import numpy as np
import pytest

from learner.bench.eval_stats import aggregate, auc, iqm, method_stats, run_eval
from learner.bench.stats import bootstrap_ci


def test_iqm_drops_the_outer_quarters_as_rliable_does():
    assert iqm(np.array([4.0, 1.0, 3.0, 2.0])) == pytest.approx(2.5)  # n=4: one cut from each end
    assert iqm(np.array([0, 1, 2, 3, 100, 4, 5, 6])) == pytest.approx(3.5)  # n=8: mean of 2, 3, 4, 5
    assert iqm(np.array([1.0, 2.0, 9.0])) == pytest.approx(4.0)  # n=3: int(0.75) = 0 cut, the mean
    np.testing.assert_allclose(iqm(np.array([[4, 1, 3, 2], [0, 0, 0, 8]]), axis=1), [2.5, 0.0])


def test_auc_is_the_mean_height_by_trapezoids():
    assert auc([0, 10, 20], [0.0, 1.0, 1.0]) == pytest.approx(0.75)  # (5 + 10) / 20
    assert auc([1000, 2000, 5000], [2.0, 4.0, 4.0]) == pytest.approx((3 * 1000 + 4 * 3000) / 4000)
    assert auc([700], [0.3]) == 0.3


def test_bootstrap_ci_of_the_iqm_ignores_one_wild_seed_the_mean_does_not():
    v = np.array([1.0] * 9 + [100.0])
    mean, lo, hi = bootstrap_ci(v, np.mean)
    assert mean == pytest.approx(10.9) and hi > 20
    mid, lo, hi = bootstrap_ci(v, iqm)
    assert mid == 1.0 and lo == 1.0  # at least half the resampled middle is ones
    assert all(math.isnan(x) for x in bootstrap_ci(np.array([np.nan]), iqm))


def test_aggregate_of_a_constant_has_a_zero_width_ci_and_one_seed_none():
    assert aggregate(np.full(5, 0.4)) == {"mean": pytest.approx(0.4), "mean_ci": [pytest.approx(0.4)] * 2,
                                          "iqm": pytest.approx(0.4), "iqm_ci": [pytest.approx(0.4)] * 2, "seeds": 5}
    one = aggregate(np.array([0.7]))
    assert one["mean"] == 0.7 and one["mean_ci"] == [None, None] and one["seeds"] == 1


def _evals(values, success=None):
    return [{"event": "eval", "env_step": 1000 * (i + 1), "labels_used": 10 * i, "return": v, "return_std": 0.0,
             "episodes": 10, **({"success": success[i]} if success else {})} for i, v in enumerate(values)]


def test_run_eval_takes_the_final_evaluation_and_the_curve_area():
    out = run_eval(_evals([10.0, 30.0, 50.0], success=[0.0, 0.5, 1.0]))
    assert [e["env_step"] for e in out["eval"]] == [1000, 2000, 3000] and "event" not in out["eval"][0]
    assert out["final_eval"] == out["eval"][-1]
    assert (out["final_return"], out["final_success"]) == (50.0, 1.0)
    assert out["auc"] == pytest.approx(30.0) and out["auc_success"] == pytest.approx(0.5)
    dmc = run_eval(_evals([1.0, 3.0]))
    assert dmc["final_success"] is None and "auc_success" not in dmc
    assert run_eval([])["final_return"] is None


def test_method_stats_pair_each_method_with_pebble_by_seed():
    runs = []
    for seed in range(6):
        base = 100.0 + 50 * seed  # seeds differ a lot; "up" adds 10 on each
        runs += [{"method": "pebble", "seed": seed, **run_eval(_evals([base]))},
                 {"method": "up", "seed": seed, **run_eval(_evals([base + 10]))}]
    stats = method_stats(runs)
    assert stats["pebble"]["final_return"]["mean"] == pytest.approx(225.0)
    assert stats["pebble"]["final_return"]["iqm"] == pytest.approx(225.0)  # middle four of 100..350
    assert stats["pebble"]["final_return"]["seeds"] == 6 and "vs_pebble" not in stats["pebble"]
    vs = stats["up"]["vs_pebble"]["final_return"]
    assert vs["diff"] == pytest.approx(10.0) and vs["ci"] == [pytest.approx(10.0)] * 2
    assert vs["seeds"] == 6 and vs["verdict"] == "beats"
    assert "final_success" not in stats["up"]  # dm_control runs have no success
