"""The `preflab` command line: bench loop end to end on a tiny run, and its input validation."""

import json
import subprocess
import sys

from click.testing import CliRunner

from app.cli import cli

TINY = ["--set", "seed_steps=50", "--set", "unsup_steps=50", "--set", "feedback_every=100",
        "--set", "segment_length=10", "--set", "hidden_dim=16", "--set", "batch_size=16",
        "--set", "reward_hidden_dim=16", "--set", "reward_updates=10",
        "--set", "reward_update_epochs=0", "--set", "eval_pairs=16"]


def test_bench_loop_writes_metrics_summary_and_curves(tmp_path):
    out = tmp_path / "bench"
    res = CliRunner().invoke(cli, ["bench", "loop", "--env", "cartpole_swingup", "--method", "pebble,sac",
                                   "--steps", "1000", "--budget", "20", "--seeds", "0", "--out", str(out),
                                   "--jobs", "2", *TINY])
    assert res.exit_code == 0, res.output
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in records if r["event"] == "episode"]
    assert {(r["method"], r["seed"]) for r in episodes} == {("pebble", 0), ("sac", 0)}
    assert all(r["env_step"] == 1000 for r in episodes)
    pebble_feedback = [r for r in records if r["event"] == "feedback"]
    assert pebble_feedback[-1]["labels_used"] == 20
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["pebble"]["labels_used"] == 20
    assert summary["methods"]["sac"]["labels_used"] == 0
    assert summary["overhead_vs_sac"]["pebble"] > 0
    (run,) = [r for r in summary["runs"] if r["method"] == "pebble"]
    assert [s["labels_used"] for s in run["sessions"]] == [r["labels_used"] for r in pebble_feedback]
    assert all(s["updates"] == 10 and s["pseudo_labels"] == 0 for s in run["sessions"])  # pebble keeps none
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "steps/s" in res.output


def test_bench_loop_rejects_bad_input_before_running(tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["bench", "loop", "--method", "rlhf", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "unknown method 'rlhf'" in res.output
    res = runner.invoke(cli, ["bench", "loop", "--set", "warp=9", "--out", str(tmp_path / "y")])
    assert res.exit_code == 2 and "unknown config field 'warp'" in res.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_console_script_help_and_error_exit_code():
    ok = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "--help"],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and "bench" in ok.stdout
    bad = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "bench", "loop",
                          "--env", "nowhere", "--out", "/tmp/never"], capture_output=True, text=True)
    assert bad.returncode == 2 and "nowhere" in bad.stderr
