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


def _apply_sets(cfg, overrides):
    """``KEY=VALUE`` onto the bench config, or onto its SemiConfig for ``semi_*``/``unlabeled_ratio``."""
    import typing
    from dataclasses import fields, replace

    from learner.config import parse_value

    for item in overrides:
        key, sep, value = item.partition("=")
        for target in ("semi", None):
            obj = cfg.semi if target else cfg
            if sep and key in {f.name for f in fields(obj)}:
                try:
                    new = replace(obj, **{key: parse_value(value, typing.get_type_hints(type(obj))[key])})
                except (TypeError, ValueError) as exc:
                    raise click.BadParameter(f"{item}: {exc}", param_hint="--set") from None
                cfg = replace(cfg, semi=new) if target else new
                break
        else:
            raise click.BadParameter(f"unknown field in {item!r} (expected KEY=VALUE)", param_hint="--set")
    return cfg


@click.command("reward")
@click.option("--env", "env", type=click.Choice(ENV_NAMES), default=None,
              help="Env whose cached segment pool is used (built on first use). Required without --pool.")
@click.option("--labels", default="50,100,200,500", show_default=True, help="Comma-separated label budgets.")
@click.option("--methods", default=_DEFAULT_METHODS, show_default=True, help="Comma-separated methods.")
@click.option("--seeds", default="0,1,2", show_default=True, help="Comma-separated seeds.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for the outputs.")
@click.option("--pool", "pool_file", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Pairs with true_rewards in the JSONL contract (.jsonl or .jsonl.gz) instead of the pool.")
@click.option("--teacher", default="oracle", show_default=True,
              help='Scripted teacher spec for the labels, e.g. "mistake:eps=0.1" (B-Pref).')
@click.option("--quick", is_flag=True, help="Tiny networks, few updates, tiny pool: seconds, for tests.")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Pool cache folder (default ~/.cache/preflab/pools).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch threads (default 2, quick 1).")
@click.option("--time-costs", is_flag=True, help="Also time reward learning at the paper's sizes (3 × 256×3).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a BenchConfig or SemiConfig field, e.g. semi_threshold=0.95.")
def reward_command(env, labels, methods, seeds, out, pool_file, teacher, quick, cache_dir, threads, time_costs,
                   overrides) -> None:
    """Train every method at every label budget and seed; write results.csv, table.md, accuracy.png."""
    from dataclasses import replace

    from learner.bench.pairs_jsonl import PairFileError
    from learner.bench.reward import BenchConfig, quick_config, run_benchmark, time_reward_learning
    from learner.semi import METHODS
    from learner.teachers import make_teacher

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
    budgets = _int_list(labels, "--labels")
    cfg = quick_config() if quick else BenchConfig()
    if threads:
        cfg = replace(cfg, threads=threads)
    cfg = _apply_sets(cfg, overrides)
    try:
        rows = run_benchmark(env, budgets, names, _int_list(seeds, "--seeds"), out, cfg, pool_file=pool_file,
                             teacher=teacher, cache_dir=cache_dir)  # fmt: skip
    except PairFileError as exc:
        raise click.ClickException(str(exc)) from None
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{len(rows)} fits -> {out}/results.csv, {out}/table.md, {out}/accuracy.png")
    if time_costs:
        costs = time_reward_learning(threads=cfg.threads)
        with open(f"{out}/timings.json", "w") as f:
            json.dump(costs, f, indent=2)
        click.echo(json.dumps(costs))
