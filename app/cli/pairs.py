"""`preflab pairs ...`: make and check pairs files (segment pairs with what rendering needs; docs/pair-files.md)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from app.cli.data import DB_HELP, database_url, open_db
from learner.config import LoopConfig
from learner.envs import ENV_NAMES


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(1)


def _existing_db(url: str | None):
    """An engine on the database ``url`` names; a SQLite file that is not there is an error, not created."""
    from sqlalchemy.engine import make_url

    parsed = make_url(database_url(url))
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        if not Path(parsed.database).is_file():
            raise FileNotFoundError(f"no database at {parsed.database}")
    return open_db(str(parsed))


@click.group("pairs")
def pairs_group() -> None:
    """Pairs files: segment pairs, each step's physics state, an optional label (JSONL, .gz allowed)."""


@pairs_group.command("make")
@click.option("--env", "env", type=click.Choice(ENV_NAMES), required=True, help="The env to roll out.")
@click.option("--source", default="random", show_default=True,
              help="random, scripted (Meta-World's metaworld.policies), checkpoint:PATH (a learner checkpoint "
                   "folder, or a folder of them: the newest; its SAC actor acts deterministically) or run:ID "
                   "(segments cut from the pairs run ID stored in the database, --db).")
@click.option("--pairs", "n_pairs", type=click.IntRange(1, 1_000_000), required=True, help="Pairs to write.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="File to write (.jsonl or .jsonl.gz); written to a temp file, then renamed.")
@click.option("--seed", type=click.IntRange(0, 2**31 - 1), default=0, show_default=True,
              help="Seeds actions, resets, Meta-World goals and the pairing: the same seed, the same file.")
@click.option("--segment-length", type=click.IntRange(1, 1000),
              help=f"Steps per segment (default: the learner's {LoopConfig.segment_length}; for run:ID the run's).")
@click.option("--db", "db_url", help="For run:ID: " + DB_HELP)
@click.option("--progress/--no-progress", default=True, help="Show a progress bar on stderr.")
def make_command(env: str, source: str, n_pairs: int, out: Path, seed: int, segment_length: int | None,
                 db_url: str | None, progress: bool) -> None:  # fmt: skip
    """Roll out SOURCE in ENV (or cut a stored run's segments), pair them, write an unlabeled pairs file."""
    from tqdm import tqdm

    from learner.pair_files import write_pair_file
    from learner.pair_make import MakeConfig, make_pairs

    t0, engine = time.perf_counter(), None
    try:
        if source.startswith("run:"):
            from app.store.run_segments import run_pairs, stored_length

            engine = _existing_db(db_url)
            segment_length = segment_length or stored_length(engine, source[4:])
            cfg = MakeConfig(env=env, source=source, pairs=n_pairs, seed=seed, segment_length=segment_length)
            pairs = run_pairs(engine, cfg)  # checks the run and plans the cuts: fails before the bar or the file
        else:
            segment_length = segment_length or LoopConfig.segment_length
            cfg = MakeConfig(env=env, source=source, pairs=n_pairs, seed=seed, segment_length=segment_length)
            pairs = make_pairs(cfg)  # sets the source up: a bad one fails here, before the bar or the file
        with tqdm(total=n_pairs, unit="pair", disable=not progress, mininterval=1.0, file=sys.stderr) as bar:

            def ticking():
                for rec in pairs:
                    yield rec
                    bar.update(1)

            n = write_pair_file(out, ticking())
    except (ValueError, FileNotFoundError, RuntimeError, KeyError) as exc:
        _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    finally:
        if engine is not None:
            engine.dispose()
    click.echo(f"wrote {n} pairs of {segment_length} steps ({env}, {source}) to {out} "
               f"in {time.perf_counter() - t0:.1f} s")  # fmt: skip


@pairs_group.command("check")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--states/--no-states", "need_states", default=True, show_default=True,
              help="Require each side's per-step physics states (what rendering, hence labeling, needs).")
def check_command(file: Path, need_states: bool) -> None:
    """Validate FILE line by line (shapes against the env, finite numbers, every state loaded into the
    simulator); writes nothing. Exits 1 with a one-line error naming the first bad line."""
    from learner.pair_files import PairFileError, read_pair_file

    n = labeled = 0
    envs: set[str] = set()
    try:
        for rec in read_pair_file(file, require_states=need_states):
            n += 1
            labeled += rec.label is not None
            envs.add(rec.env)
    except (PairFileError, OSError) as exc:
        _fail(str(exc))
    if n == 0:
        _fail(f"{file}: no pairs in the file")
    click.echo(f"{file}: {n} valid pairs ({labeled} labeled) of {', '.join(sorted(envs))}")
