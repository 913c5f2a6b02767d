"""`preflab bench loop`: full PEBBLE(+SSL) runs in oracle mode, several (method, seed) runs in parallel.

Writes ``metrics.jsonl`` (one record per episode, feedback session and evaluation, tagged with method
and seed), ``summary.json`` (evaluation curves, final scores and AUC, labels, throughput per run; mean and
IQM with CIs and Δ vs pebble per method), ``eval.png`` (evaluation curves) and ``curves.png`` (training
episodes).
Runs that share one invocation share the machine, so their throughput ratios are measured fairly.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Hashable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from learner.bench.eval_stats import method_stats, run_eval
from learner.bench.plots import plot_curves, plot_eval
from learner.bench.runner import Runner
from learner.config import RunConfig, apply_overrides, preset
from learner.envs import ENVS


def make_config(
    env: str,
    method: str,
    seed: int,
    steps: int,
    budget: int | None,
    preset_name: str,
    overrides: list[str],
    threads: int,
) -> RunConfig:
    """The run's config: preset for the env, then the command's fields, then ``--set`` overrides."""
    cfg = preset(preset_name, env)
    loop = replace(
        cfg.loop,
        method=method,
        seed=seed,
        steps=steps,
        threads=threads,
        budget=cfg.loop.budget if budget is None else budget,
    )
    return apply_overrides(replace(cfg, loop=loop), overrides)


_progress = None  # the parent's shared step counter, set in each pool process by _init_worker


def _init_worker(counter) -> None:
    global _progress
    _progress = counter


def _worker(cfg: RunConfig) -> dict:
    """One run; its metrics come back in the result (a Ray task's host shares no folder with ours)."""
    import tempfile

    # Imported in the child so that each process sets up torch threads and GL on its own.
    from learner.loop import Learner
    from learner.metrics import JsonlSink

    with tempfile.TemporaryDirectory(prefix="preflab-loop-") as tmp:
        part = Path(tmp) / "metrics.jsonl"
        sink = JsonlSink(str(part), method=cfg.loop.method, seed=cfg.loop.seed)
        learner = Learner(cfg, sink=sink)
        t0 = time.perf_counter()
        done = 0

        def tick(n: int) -> None:
            nonlocal done
            done += n
            if done % 100 == 0 and _progress is not None:
                with _progress.get_lock():
                    _progress.value += 100

        learner.run(progress=tick)
        wall = time.perf_counter() - t0
        eval_s = learner.timings.get("eval", 0.0)
        sink.close()
        records = [json.loads(line) for line in part.read_text().splitlines()]
    acc = learner.last_accuracy
    return {
        "method": cfg.loop.method,
        "seed": cfg.loop.seed,
        "steps": learner.step_count,
        # Throughput leaves the evaluation episodes out: they cost every method alike and are not training.
        "wall_s": wall,
        "eval_s": eval_s,
        "steps_per_s": learner.step_count / (wall - eval_s),
        "labels_used": learner.labels_used,
        "reward_accuracy": None if acc != acc else acc,
        "timings_s": learner.timings,  # NaN is not JSON
        "records": records,
    }


def _run_local(tasks: list, jobs: int, total_steps: int, show_progress: bool) -> Iterator[tuple[Hashable, Any]]:
    """The runs in a local pool of ``jobs`` processes, with a progress bar over env steps."""
    from tqdm import tqdm

    ctx = mp.get_context("spawn")
    counter = ctx.Value("q", 0)
    bar = tqdm(total=total_steps, unit="step", disable=not show_progress, mininterval=2.0)
    with ctx.Pool(jobs, initializer=_init_worker, initargs=(counter,)) as pool, bar:
        pending = {key: pool.apply_async(fn, args) for key, fn, args in tasks}
        while pending:
            time.sleep(0.5)
            bar.n = counter.value
            bar.refresh()
            for key in [k for k, r in pending.items() if r.ready()]:
                try:
                    yield key, pending.pop(key).get()
                except Exception as exc:  # noqa: BLE001 - reported with the run's (method, seed)
                    yield key, exc
        bar.n = total_steps
        bar.refresh()


def _run_on(runner: Runner, tasks: list, show_progress: bool) -> Iterator[tuple[Hashable, Any]]:
    """The runs through ``runner`` (Ray), with a progress bar over finished runs."""
    from tqdm import tqdm

    with tqdm(total=len(tasks), unit="run", disable=not show_progress) as bar:
        for key, result in runner.run(tasks):
            bar.update(1)
            yield key, result


def _summarise(records: list[dict], runs: list[dict]) -> dict:
    episodes = [r for r in records if r.get("event") == "episode"]
    per_run = []
    for run in runs:
        mine = [r for r in episodes if r["method"] == run["method"] and r["seed"] == run["seed"]]
        last = mine[-5:]
        sessions = [r for r in records if r.get("event") == "feedback" and r["method"] == run["method"]
                    and r["seed"] == run["seed"]]  # fmt: skip
        evals = [r for r in records if r.get("event") == "eval" and r["method"] == run["method"]
                 and r["seed"] == run["seed"]]  # fmt: skip
        per_run.append(
            {
                **run,
                # final_return / final_success: the final deterministic evaluation's (B-Pref); train_*: the
                # mean of the last 5 training episodes (sampled actions), what final_* meant before.
                **run_eval(evals),
                "train_final_return": float(np.mean([r["episode_return"] for r in last])) if last else None,
                "train_final_success": float(np.mean([r["success"] for r in last])) if last else None,
                # What the reward learner did at each feedback session (pseudo-labels: distinct unlabeled pairs
                # kept and their agreement with the true reward; train accuracy after the session's fit).
                "sessions": [
                    {
                        k: s.get(k)
                        for k in (
                            "env_step",
                            "labels_used",
                            "pseudo_labels",
                            "pseudo_label_accuracy",
                            "pseudo_label_candidates",
                            "teacher_train_accuracy",
                            "train_accuracy",
                            "updates",
                            "reward_accuracy",
                        )
                    }
                    for s in sessions
                ],
            }
        )
    by_method: dict[str, dict] = {}
    stats = method_stats(per_run)
    for m in dict.fromkeys(r["method"] for r in per_run):
        rs = [r for r in per_run if r["method"] == m]
        finals = [r["final_return"] for r in rs if r["final_return"] is not None]
        by_method[m] = {
            "steps_per_s": float(np.mean([r["steps_per_s"] for r in rs])),
            "final_return_mean": float(np.mean(finals)) if finals else None,
            "final_return_std": float(np.std(finals)) if finals else None,
            "final_success_mean": _mean([r["final_success"] for r in rs]),  # None for dm_control
            "train_final_return_mean": _mean([r["train_final_return"] for r in rs]),
            "train_final_success_mean": _mean([r["train_final_success"] for r in rs]),
            "labels_used": int(np.mean([r["labels_used"] for r in rs])),
            **stats.get(m, {}),
        }
    summary: dict = {"runs": per_run, "methods": by_method}
    if "sac" in by_method:
        base = by_method["sac"]["steps_per_s"]
        summary["overhead_vs_sac"] = {m: base / v["steps_per_s"] for m, v in by_method.items() if m != "sac"}
    return summary


def _mean(values: list) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def bench_loop(
    env: str,
    methods: list[str],
    steps: int,
    budget: int | None,
    seeds: list[int],
    out: str | Path,
    preset_name: str = "cpu",
    overrides: list[str] | None = None,
    jobs: int = 0,
    show_progress: bool = True,
    runner: Runner | None = None,
) -> dict:
    """Run every (method, seed) and write metrics.jsonl, summary.json, eval.png and curves.png into ``out``:
    in a local pool of ``jobs`` processes, or through ``runner`` (Ray). Runs that fail are named in
    the RuntimeError raised after the files are written from the runs that finished."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(m, s) for s in seeds for m in methods]
    jobs = jobs or min(len(runs), os.cpu_count() or 1)
    threads = max(1, (os.cpu_count() or 1) // jobs) if runner is None else getattr(runner, "threads", 1)
    configs = [make_config(env, m, s, steps, budget, preset_name, overrides or [], threads) for m, s in runs]
    tasks = [((c.loop.method, c.loop.seed), _worker, (c,)) for c in configs]
    stream = (_run_local(tasks, jobs, steps * len(runs), show_progress) if runner is None
              else _run_on(runner, tasks, show_progress))  # fmt: skip
    finished: dict[Hashable, dict] = {}
    failures: list[str] = []
    for (m, s), result in stream:
        if isinstance(result, Exception):
            failures.append(f"{m} seed {s}: {type(result).__name__}: {result}")
        else:
            finished[(m, s)] = result
    # Records and runs in the order asked for, whatever order they finished in: the same sweep gives
    # the same files on any runner.
    results = [finished[r] for r in runs if r in finished]
    records = [rec for res in results for rec in res.pop("records")]
    tmp = out / "metrics.jsonl.tmp"
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    os.replace(tmp, out / "metrics.jsonl")
    summary = {
        "env": env,
        "preset": preset_name,
        "steps": steps,
        "seeds": seeds,
        "jobs": jobs,
        "threads_per_job": threads,
        "config": configs[0].as_dict(),
        **_summarise(records, results),
    }
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    os.replace(tmp, out / "summary.json")
    key = "success" if ENVS[env].family == "metaworld" else "episode_return"
    plot_curves(records, out / "curves.png", title=f"{env} ({preset_name} preset)", key=key)
    plot_eval(records, out / "eval.png", title=f"{env} ({preset_name} preset), evaluation",
              success=ENVS[env].family == "metaworld")  # fmt: skip
    if failures:
        raise RuntimeError(f"{len(failures)} of {len(runs)} runs failed (the rest are in {out}): "
                           + "; ".join(failures))  # fmt: skip
    return summary
