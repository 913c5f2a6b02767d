"""`preflab bench reward`: label efficiency of reward learning alone (learner.bench.reward)."""

from __future__ import annotations

import json

import click

from learner.envs import ENV_NAMES

_DEFAULT_METHODS = "pebble,pl,surf,cr,fixmatch,ns,strapper"


def _int_list(value: str, name: str) -> list[int]:
    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {value!r}", param_hint=name) from None
    if not out or any(v < 0 for v in out):
        raise click.BadParameter(f"expected non-negative integers, got {value!r}", param_hint=name)
    return out


def _check_ray(address: str | None) -> None:
    """Fail before any work when ``--ray`` is asked for and Ray is not installed."""
    if address is None:
        return
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise click.UsageError("--ray needs Ray, an optional extra: pip install -e '.[ray]'")


def _apply_sets(cfg, overrides):
    """``KEY=VALUE`` onto the bench config, its RewardConfig (``reward_*``) or its SemiConfig (``semi_*``, ...)."""
    import typing
    from dataclasses import fields, replace

    from learner.config import parse_value

    for item in overrides:
        key, sep, value = item.partition("=")
        for target in ("semi", "reward", None):
            obj = getattr(cfg, target) if target else cfg
            if sep and key in {f.name for f in fields(obj)} and key not in ("semi", "reward", "pool"):
                try:
                    new = replace(obj, **{key: parse_value(value, typing.get_type_hints(type(obj))[key])})
                except (TypeError, ValueError) as exc:
                    raise click.BadParameter(f"{item}: {exc}", param_hint="--set") from None
                cfg = replace(cfg, **{target: new}) if target else new
                break
        else:
            raise click.BadParameter(f"unknown field in {item!r} (expected KEY=VALUE)", param_hint="--set")
    return cfg


@click.command("reward")
@click.option("--env", "env", type=click.Choice(ENV_NAMES), default=None,
              help="Env whose cached segment pool is used (built on first use). Required without --pool.")
@click.option("--labels", default=None, help="Comma-separated budgets [default: 50,100,200,500,1000; quick 20,50].")
@click.option("--methods", default=_DEFAULT_METHODS, show_default=True, help="Comma-separated methods.")
@click.option("--seeds", default=None, help="Comma-separated paired seeds [default: 0-9; quick 0,1,2].")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for the outputs.")
@click.option("--pool", "pool_file", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Pairs with true_rewards in the JSONL contract (.jsonl or .jsonl.gz) instead of the pool.")
@click.option("--teacher", default="oracle", show_default=True,
              help='Scripted teacher spec for the labels, e.g. "mistake:eps=0.1" (B-Pref).')
@click.option("--quick", is_flag=True, help="Tiny networks, few updates, tiny pool: seconds, for tests.")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Pool cache folder (default ~/.cache/preflab/pools).")
@click.option("--jobs", type=click.IntRange(min=0), default=0, show_default=True,
              help="Worker processes, one torch thread each (0: one per core; 1: in this process).")
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None, metavar="[ADDRESS]",
              help="Run each fit as a Ray task: alone, a local Ray; 'auto' or HOST:PORT joins a cluster.")
@click.option("--preset", "size", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True,
              help="Reward nets: cpu (3 × 64×2, batch 64, μ 1) or paper (3 × 256×3, batch 128, μ 4).")
@click.option("--validation", is_flag=True,
              help="Run on the validation pool (pool seed 1), where schedules and thresholds are chosen.")
@click.option("--time-costs", is_flag=True, help="Also time reward learning at the paper's sizes (3 × 256×3).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a BenchConfig, RewardConfig or SemiConfig field, e.g. semi_threshold=0.95.")
@click.option("--tier", type=click.Choice(["validation", "main", "ablation", "breadth", "size"]), default=None,
              help="Run a whole tier of docs/benchmarks.md into --out/<run>/ (ignores the run options above but "
                   "--labels, which then fits only those budgets now: a slice). A run without pebble (the "
                   "ablation's) is compared with the pebble of the run it names, read from its journal in "
                   "--out/<run> or, for another tier's, --out/../<tier>/<run>: give tiers sibling folders.")
@click.option("--device", default="cpu", show_default=True,
              help="torch device of the fits: cpu, cuda, cuda:N or auto (a GPU when one is visible).")
@click.option("--only", default="", help="With --tier: comma-separated run names to do (default all).")
@click.option("--report-only", is_flag=True,
              help="Fit nothing: write the tables from the fits already journaled in --out (a stopped sweep so far).")
def reward_command(env, labels, methods, seeds, out, pool_file, teacher, quick, cache_dir, jobs, ray_address, size,
                   validation, time_costs, overrides, tier, device, only, report_only) -> None:
    """Train every method at every label budget and seed; write results.csv, table.md, accuracy.png."""
    from dataclasses import replace

    from learner.bench.pairs_jsonl import PairFileError
    from learner.bench.reward import BenchConfig, paper_config, quick_config, run_benchmark, time_reward_learning
    from learner.bench.runner import make_runner
    from learner.device import resolve_device
    from learner.semi import METHODS
    from learner.teachers import make_teacher

    _check_ray(ray_address)
    try:
        resolve_device(device)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--device") from None
    if tier is not None:
        from learner.bench.tiers import run_tier

        slice_ = tuple(_int_list(labels, "--labels")) if labels else ()
        done = run_tier(tier, out, make_runner(jobs, ray_address), cache_dir, tuple(n for n in only.split(",") if n),
                        report_only=report_only, labels=slice_, device=device)  # fmt: skip
        for r in done:
            click.echo(f"{r['name']}: {r['fits']} fits in {r['wall_s']:.0f} s -> {out}/{r['name']}/")
        return
    if env is None and pool_file is None:
        raise click.UsageError("give --env NAME or --pool FILE.jsonl")
    names = [m.strip() for m in methods.split(",") if m.strip()]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise click.BadParameter(f"unknown method {bad[0] if bad else ''!r}; choose from {', '.join(sorted(METHODS))}",
                                 param_hint="--methods")  # fmt: skip
    try:
        make_teacher(teacher, 0)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--teacher") from None
    labels = labels or ("20,50" if quick else "50,100,200,500,1000")
    seeds = seeds or ("0,1,2" if quick else ",".join(map(str, range(10))))
    budgets = _int_list(labels, "--labels")
    cfg = quick_config() if quick else paper_config() if size == "paper" else BenchConfig()
    if validation:
        cfg = replace(cfg, pool_seed=1)
    cfg = _apply_sets(replace(cfg, device=device), overrides)
    try:
        rows = run_benchmark(env, budgets, names, _int_list(seeds, "--seeds"), out, cfg, pool_file=pool_file,
                             teacher=teacher, cache_dir=cache_dir, runner=make_runner(jobs, ray_address),
                             report_only=report_only)  # fmt: skip
    except PairFileError as exc:
        raise click.ClickException(str(exc)) from None
    except (ValueError, RuntimeError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{len(rows)} fits -> {out}/results.csv, {out}/table.md, {out}/accuracy.png, {out}/updates.png")
    if time_costs:
        costs = time_reward_learning(threads=2)
        with open(f"{out}/timings.json", "w") as f:
            json.dump(costs, f, indent=2)
        click.echo(json.dumps(costs))
