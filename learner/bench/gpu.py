"""`preflab bench gpu`: the size tier and the return study at the paper's scale, on one GPU machine (issue 24).

One command for a machine this project does not have: the ``size`` tier (the paper's reward nets, five
seeds) and the ``paper-{env}`` return studies (the ``paper`` preset's horizon, budget and nets; every arm,
five paired seeds), each in one process per seed on ``device``; the command turns MuJoCo rendering off
(``MUJOCO_GL=disable`` for its workers: nothing here renders, and a GPU box need not have EGL). Both are
journaled, so the same command resumes a stopped slice.
``tiny`` runs the same path at seconds' scale (the quick pool, 300-step runs) so it is tested on CPUs.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

from learner.bench.returns import RETURN_ARMS, STUDIES, STUDY_ENVS, Study, run_study
from learner.device import resolve_device

#: A study small enough for a test on two cores: every arm, two seeds, a few hundred steps.
TINY_SETS = ("eval_every=150", "eval_episodes=2", "seed_steps=50", "unsup_steps=100", "feedback_every=75",
             "queries_per_session=2", "segment_length=10", "crop_margin=2", "reward_updates=10",
             "reward_update_epochs=0", "eval_pairs=8", "large_batch=2", "batch_size=32", "hidden_dim=32",
             "reward_hidden_dim=16", "semi_crop_window=2", "semi_crop_range=2")  # fmt: skip


def tiny_study(env: str) -> Study:
    """The return study's arms at 300 steps, 4 labels and two seeds: the GPU command's path, testable on CPU."""
    return Study(env, 300, 4, RETURN_ARMS, (0, 1), sets=TINY_SETS)


def run_gpu(out: str | Path, device: str = "auto", envs: tuple[str, ...] = STUDY_ENVS, tiny: bool = False,
            parts: tuple[str, ...] = ("size", "returns"), minutes: float | None = None,
            show_progress: bool = True) -> dict:  # fmt: skip
    """Run ``parts`` into ``out/size/`` and ``out/returns/<study>/``; write and return ``out/gpu.json`` (the
    device, each part's wall time and where its tables are)."""
    import torch

    dev = resolve_device(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"device": dev, "gpu": torch.cuda.get_device_name(dev) if dev.startswith("cuda") else None,
                    "mujoco_gl": os.environ.get("MUJOCO_GL"), "tiny": tiny, "parts": {}}  # fmt: skip
    if "size" in parts:
        t0 = time.perf_counter()
        report["parts"]["size"] = {"runs": _size(out / "size", dev, envs, tiny, show_progress),
                                   "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    if "returns" in parts:
        for env in envs:
            name = f"tiny-{env}" if tiny else f"paper-{env}"
            study = tiny_study(env) if tiny else STUDIES[name]
            t0 = time.perf_counter()
            summary = run_study(name, out / "returns" / name, jobs=len(study.seeds), show_progress=show_progress,
                                study=study, minutes=minutes, device=dev)  # fmt: skip
            report["parts"][name] = {"runs": len(summary["runs"]), "unfinished": summary["unfinished"],
                                     "wall_s": round(time.perf_counter() - t0, 1),
                                     "table": str(out / "returns" / name / "table.md")}  # fmt: skip
    tmp = out / "gpu.json.tmp"
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(out / "gpu.json")
    return report


def _size(out: Path, device: str, envs: tuple[str, ...], tiny: bool, show_progress: bool) -> list[dict]:
    """The size tier (one worker per seed), or at tiny scale the quick pool's fits of its methods."""
    from learner.bench.reward import quick_config, run_benchmark
    from learner.bench.runner import make_runner
    from learner.bench.tiers import TIERS, run_tier

    if not tiny:
        runs = [r for r in TIERS["size"] if r.env in envs]
        runner = make_runner(max(len(r.seeds) for r in runs))
        return run_tier("size", out, runner, only=tuple(r.name for r in runs), device=device)
    done = []
    for env in envs:
        t0 = time.perf_counter()
        rows = run_benchmark(env, [20], ["pebble", "surf", "strapper"], [0, 1], out / f"tiny-{env}",
                             replace(quick_config(), device=device), runner=make_runner(2),
                             show_progress=show_progress)  # fmt: skip
        done.append({"name": f"tiny-{env}", "fits": len(rows), "wall_s": round(time.perf_counter() - t0, 1)})
    return done
