"""`bench loop` on a tiny Meta-World sweep: evaluation curves, scores across seeds and the eval plot."""

import json

import pytest

from learner.bench.loop import bench_loop
from learner.bench.runner import Serial

TINY = ["seed_steps=100", "unsup_steps=50", "feedback_every=100", "budget=20", "segment_length=10",
        "hidden_dim=16", "batch_size=16", "reward_hidden_dim=16", "reward_hidden_depth=1", "reward_updates=10",
        "reward_update_epochs=0", "eval_pairs=16", "eval_every=200", "eval_episodes=1"]  # fmt: skip


@pytest.mark.slow  # four real runs with their evaluations: ~15 s on two shared cores
def test_bench_loop_writes_evaluation_curves_scores_and_plot(tmp_path):
    summary = bench_loop("button-press", ["pebble", "sac"], 300, None, [0, 1], tmp_path, overrides=TINY,
                         show_progress=False, runner=Serial())  # fmt: skip
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["methods"].keys() == summary["methods"].keys() == {"pebble", "sac"}
    for run in written["runs"]:
        assert [e["env_step"] for e in run["eval"]] == [200, 300]  # every 200 steps, then the final one
        assert all(set(e) == {"env_step", "labels_used", "return", "return_std", "success", "episodes"}
                   for e in run["eval"])  # fmt: skip
        assert run["final_eval"] == run["eval"][-1]
        assert run["final_return"] == run["eval"][-1]["return"] and run["final_success"] in (0.0, 1.0)
        assert run["auc"] == pytest.approx((run["eval"][0]["return"] + run["eval"][1]["return"]) / 2)
        assert 0.0 <= run["auc_success"] <= 1.0
        assert run["train_final_return"] is None  # no training episode (500 steps) has ended yet
        assert 0 < run["eval_s"] < run["wall_s"] and run["steps_per_s"] > run["steps"] / run["wall_s"]  # eval left out
        if run["method"] == "pebble":
            assert "train_accuracy" in run["sessions"][0]
    pebble, sac = written["methods"]["pebble"], written["methods"]["sac"]
    assert pebble["final_return"]["seeds"] == 2 and pebble["final_return"]["mean_ci"][0] is not None
    assert pebble["final_return_mean"] == pytest.approx(pebble["final_return"]["mean"])
    assert set(sac["vs_pebble"]) == {"final_return", "final_success", "auc", "auc_success"}
    assert sac["vs_pebble"]["auc"]["seeds"] == 2
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["event"] == "eval" for r in records) == 8  # 2 methods x 2 seeds x 2 evaluations
    png = (tmp_path / "eval.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
