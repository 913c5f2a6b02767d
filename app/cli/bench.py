"""`preflab bench ...`: headless benchmarks (the full loop, SAC update cost)."""

from __future__ import annotations

import json
import sys

import click

from app.bench.pseudo_render import pseudo_render_command
from app.bench.render import render_command
from app.bench.research_view import review_command, strips_command
from app.cli.bench_reward import _check_ray, reward_command
from learner.envs import ENV_NAMES


def _int_list(value: str) -> list[int]:
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {value!r}") from None


@click.group("bench")
def bench_group() -> None:
    """Headless benchmarks; each writes its results into --out."""


@bench_group.command("returns")
@click.option("--study", required=True, help="A study of learner/bench/returns.py STUDIES, e.g. calibrate-walker_walk.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="The study's folder (its journal).")
@click.option("--arms", default="", help="Comma-separated arms: one slice of the study (default: all).")
@click.option("--seeds", default="", help="Comma-separated seeds: one slice of the study (default: all).")
@click.option("--jobs", type=click.IntRange(min=0), default=0, help="Parallel runs (0: one per core).")
@click.option("--report-only", is_flag=True, help="Only rewrite summary.json, table.md and eval.png from the journal.")
@click.option("--minutes", type=click.FloatRange(min=0.1), default=None,
              help="End this slice after M minutes: unfinished runs checkpoint and go on at the next call.")
@click.option("--device", default="cpu", show_default=True, help="torch device: cpu, cuda, cuda:N or auto.")
def returns_command(study, out, arms, seeds, jobs, report_only, minutes, device) -> None:
    """The return study in slices: every finished (arm, seed) run is journaled in OUT/runs.jsonl."""
    from learner.bench.returns import STUDIES, run_study

    if study not in STUDIES:
        raise click.BadParameter(f"unknown study {study!r}; choose one of {', '.join(STUDIES)}", param_hint="--study")
    try:
        summary = run_study(study, out, [a for a in arms.split(",") if a] or None, _int_list(seeds) or None, jobs,
                            report_only, minutes=minutes, device=device)  # fmt: skip
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    for run, why in summary.get("incomplete", {}).items():
        click.echo(f"warning: {run} is run again: {why}", err=True)
    left = "; ".join(f"{k} at step {v:,}" for k, v in summary["unfinished"].items())
    click.echo(f"{len(summary['runs'])} complete runs in the journal; report in {out}/table.md"
               + (f"; unfinished (same command goes on): {left}" if left else ""))


@bench_group.command("loop")
@click.option("--env", "env", type=click.Choice(ENV_NAMES), default="walker_walk", show_default=True)
@click.option("--method", default="pebble", show_default=True,
              help="Method, or several comma-separated (e.g. pebble,sac: sac = SAC on the true reward).")
@click.option("--steps", type=click.IntRange(min=1), default=50_000, show_default=True)
@click.option("--budget", type=click.IntRange(min=0), default=None, help="Max labels (default: the preset's).")
@click.option("--seeds", default="0", show_default=True, help="Comma-separated seeds.")
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--preset", "preset_name", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override any config field.")
@click.option("--jobs", type=click.IntRange(min=0), default=0, help="Parallel runs (0: one per core).")
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None, metavar="[ADDRESS]",
              help="Run each (method, seed) as a Ray task: alone, a local Ray; 'auto' or HOST:PORT joins a cluster.")
@click.option("--update-bench/--no-update-bench", default=False,
              help="Also time one SAC update at cpu and paper sizes, ours vs Stable-Baselines3.")
def loop_command(env, method, steps, budget, seeds, out, preset_name, overrides, jobs, ray_address,
                 update_bench) -> None:  # fmt: skip
    """Run PEBBLE (or another method) in oracle mode for each seed; write metrics, summary and curves."""
    from learner.bench.loop import bench_loop
    from learner.config import apply_overrides, preset
    from learner.loop import METHODS

    methods = [m.strip() for m in method.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise click.BadParameter(f"unknown method {bad[0]!r}; choose from {', '.join(METHODS)}", param_hint="--method")
    try:
        apply_overrides(preset(preset_name, env), list(overrides))  # fail before any work starts
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--set") from None
    _check_ray(ray_address)
    runner = None
    if ray_address is not None:
        from learner.bench.runner import make_runner

        runner = make_runner(0, ray_address)
    try:
        summary = bench_loop(env, methods, steps, budget, _int_list(seeds), out, preset_name, list(overrides), jobs,
                             runner=runner)  # fmt: skip
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    if update_bench:
        from learner.bench.update import bench_update

        summary["update_ms"] = bench_update()
        with open(f"{out}/summary.json", "w") as f:
            json.dump(summary, f, indent=2, default=str)
    for m, row in summary["methods"].items():
        click.echo(f"{m}: {row['steps_per_s']:.1f} steps/s, final return {row['final_return_mean']}, "
                   f"labels {row['labels_used']}")
    for m, ratio in summary.get("overhead_vs_sac", {}).items():
        click.echo(f"{m}: {ratio:.2f}x the time of bare SAC per env step")
    for row in summary.get("update_ms", []):
        click.echo(f"update {row['hidden_dim']}x{row['hidden_depth']} batch {row['batch_size']}: "
                   f"ours {row['ours_ms']:.1f} ms, SB3 {row['sb3_ms']} ms")
    sys.stdout.flush()


bench_group.add_command(render_command)
bench_group.add_command(pseudo_render_command)
bench_group.add_command(review_command)
bench_group.add_command(strips_command)
bench_group.add_command(reward_command)


@bench_group.command("gpu")
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Folder: size/, returns/<study>/, gpu.json.")
@click.option("--device", default="auto", show_default=True, help="torch device: cuda, cuda:N, auto or cpu.")
@click.option("--envs", default="button-press,walker_walk", show_default=True, help="Comma-separated envs.")
@click.option("--part", "parts", default="size,returns", show_default=True, help="size, returns or both.")
@click.option("--minutes", type=click.FloatRange(min=0.1), default=None,
              help="End each return study's slice after M minutes (the same command goes on).")
@click.option("--tiny", is_flag=True, help="The same path at seconds' scale, on any machine (a check, not a result).")
def gpu_command(out, device, envs, parts, minutes, tiny) -> None:
    """The size tier and the return study at the paper's scale, one process per seed, rendering off."""
    import os

    os.environ["MUJOCO_GL"] = "disable"  # this command's own process; its spawned workers inherit it
    from learner.bench.gpu import run_gpu
    from learner.bench.returns import STUDY_ENVS

    names = tuple(e for e in envs.split(",") if e)
    chosen = tuple(p for p in parts.split(",") if p)
    if not names or set(names) - set(STUDY_ENVS):
        raise click.BadParameter(f"choose from {', '.join(STUDY_ENVS)}", param_hint="--envs")
    if not chosen or set(chosen) - {"size", "returns"}:
        raise click.BadParameter("size, returns or size,returns", param_hint="--part")
    try:
        report = run_gpu(out, device, names, tiny, chosen, minutes)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    for part, info in report["parts"].items():
        click.echo(f"{part}: {info['wall_s']:.0f} s" + (f", unfinished {info['unfinished']}" if info.get("unfinished")
                                                         else ""))  # fmt: skip
    click.echo(f"device {report['device']} ({report['gpu'] or 'no GPU'}); report in {out}/gpu.json")
