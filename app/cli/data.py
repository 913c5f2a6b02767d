"""Click commands for data and accounts: ``export``, ``import``, ``user add``, ``migrate``.

The lead wires them into the top-level group: ``for c in app.cli_data.COMMANDS: main.add_command(c)``.
"""

from __future__ import annotations

import os
import sys
from datetime import datetime, timezone
from pathlib import Path

import click
from sqlalchemy import Engine

from app.store import db
from app.store.datasets import ImportFailed, import_jsonl, write_export
from app.store.migrations import migrate
from app.store.offline_export import FORMATS, ExportFilter, write_pt
from app.store.users import create_user

DB_HELP = "SQLAlchemy URL (default: $DATABASE_URL, else sqlite:///instance/preflab.sqlite)."


def database_url(url: str | None) -> str:
    """The URL to use: the option, ``DATABASE_URL``, or the default instance file."""
    if url:
        return url
    if os.environ.get("DATABASE_URL"):
        return os.environ["DATABASE_URL"]
    inst = Path(os.environ.get("PREFLAB_INSTANCE", "instance")).resolve()
    inst.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{inst / 'preflab.sqlite'}"


def open_db(url: str | None) -> Engine:
    """An engine on an up-to-date schema."""
    engine = db.make_engine(database_url(url))
    migrate(engine)
    return engine


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(1)


@click.command("export")
@click.option("--db", "db_url", help=DB_HELP)
@click.option(
    "--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="File to write (.jsonl / .npz)."
)
@click.option("--run", "run_id", help="Only pairs of this run.")
@click.option("--source", type=click.Choice(["human", "oracle"]), help="Only labels from this source.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="jsonl", show_default=True,
              help="jsonl: one line per label. preference-transformer: one .npz of Preference Transformer's "
                   "pref_dataset (observations, actions, observations_2, actions_2, timestep_1, timestep_2, "
                   "labels), one row per pair, its label the majority of its answers.")
@click.option("--since", type=click.DateTime(["%Y-%m-%dT%H:%M:%S", "%Y-%m-%d"]),
              help="preference-transformer: only labels given at or after this UTC time.")
@click.option("--excluded/--no-excluded", default=False, help="preference-transformer: count excluded annotators.")
@click.option("--gold/--no-gold", default=False, help="preference-transformer: also export gold pairs.")
def export_cmd(db_url: str | None, out: Path, run_id: str | None, source: str | None, fmt: str,
               since: datetime | None, excluded: bool, gold: bool) -> None:  # fmt: skip
    """Write labeled pairs (written to a temp file, then renamed)."""
    if fmt == "jsonl" and (since is not None or excluded or gold):
        _fail("--since, --excluded and --gold filter --format preference-transformer; the JSONL has every label")
    try:
        if fmt == "jsonl":
            n = write_export(open_db(db_url), out, run_id, source)
        else:
            since = since.replace(tzinfo=timezone.utc) if since is not None else None
            f = ExportFilter(run_id=run_id, source=source or "human", since=since, excluded=excluded, gold=gold)
            n = write_pt(open_db(db_url), out, f)
            click.echo(f"wrote {n} pairs ({fmt}) to {out}")
            return
    except Exception as exc:  # noqa: BLE001 - one-line message contract
        _fail(f"{type(exc).__name__}: {exc}")
    click.echo(f"wrote {n} labels to {out}")


@click.command("import")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--db", "db_url", help=DB_HELP)
def import_cmd(file: Path, db_url: str | None) -> None:
    """Import a JSONL file: every line is checked first; nothing is written if any line is bad."""
    engine = open_db(db_url)
    def lines():
        with open(file, "rb") as f:  # read twice (check, then write): never the whole file in memory
            yield from f

    try:
        result = import_jsonl(engine, lines)
    except ImportFailed as exc:
        _fail(str(exc))
    click.echo(f"added {result.pairs_added} pairs and {result.labels_added} labels from {result.lines} lines")


@click.group("user")
def user_group() -> None:
    """Manage accounts."""


@user_group.command("add")
@click.argument("name")
@click.option("--role", type=click.Choice(["annotator", "researcher"]), required=True)
@click.option("--db", "db_url", help=DB_HELP)
def user_add(name: str, role: str, db_url: str | None) -> None:
    """Create an account; its new password is printed alone on the last line."""
    try:
        password = db.transact(open_db(db_url), create_user, name, role)
    except ValueError as exc:
        _fail(str(exc))
    click.echo(f"created {role} {name}; password:")
    click.echo(password)


@click.command("migrate")
@click.option("--db", "db_url", help=DB_HELP)
def migrate_cmd(db_url: str | None) -> None:
    """Bring a database's schema up to date (labels are kept)."""
    engine = db.make_engine(database_url(db_url))
    changes = migrate(engine)
    click.echo("\n".join(changes) if changes else "schema is up to date")


COMMANDS = (export_cmd, import_cmd, user_group, migrate_cmd)
