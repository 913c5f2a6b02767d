"""The GPU command (issue 24, item 5): device selection, and its whole path at a tiny scale on this CPU."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from learner.bench.returns import RETURN_ARMS
from learner.device import resolve_device


def test_device_strings_are_checked_before_any_work():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda:0")


def test_a_cuda_run_on_a_machine_without_one_fails_at_once(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    cli = Path(sys.executable).with_name("preflab")
    done = subprocess.run([str(cli), "bench", "returns", "--study", "calibrate-walker_walk", "--out", str(tmp_path),
                           "--device", "cuda"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode != 0 and "no CUDA GPU" in done.stderr
    assert not (tmp_path / "runs.jsonl").exists()


def test_the_gpu_command_runs_every_part_tiny_with_rendering_off(tmp_path):
    cli = Path(sys.executable).with_name("preflab")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run([str(cli), "bench", "gpu", "--out", str(tmp_path), "--device", "cpu", "--envs",
                           "button-press", "--tiny"], capture_output=True, text=True, timeout=600, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((tmp_path / "gpu.json").read_text())
    assert report["device"] == "cpu" and report["mujoco_gl"] == "disable" and report["tiny"] is True
    size = report["parts"]["size"]["runs"]
    assert [r["fits"] for r in size] == [6]  # pebble, surf, strapper × 2 seeds at 20 labels
    runs = [json.loads(x) for x in (tmp_path / "returns/tiny-button-press/runs.jsonl").read_text().splitlines()]
    assert sorted((r["arm"], r["seed"]) for r in runs) == sorted((a.name, s) for a in RETURN_ARMS for s in (0, 1))
    for r in runs:  # every run reached its horizon and evaluated on the way (150, 300)
        evals = [x for x in r["result"]["records"] if x.get("event") == "eval"]
        assert r["result"]["steps"] == 300 and [e["env_step"] for e in evals] == [150, 300]
    assert "strapper-paper" in (tmp_path / "returns/tiny-button-press/table.md").read_text()
