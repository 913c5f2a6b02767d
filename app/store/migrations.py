"""Schema migrations without Alembic: a version table, an additive step and numbered explicit steps.

How an existing database is brought up to date (``migrate``, run by ``create_app`` and by every CLI
command that opens a database):

1. Missing tables are created and missing columns are added with ``ALTER TABLE … ADD COLUMN``
   (nullable, with the column's scalar default), missing indexes are created. Rows are never touched,
   so labels survive every upgrade.
2. Changes that are not additive (renames, type changes, data moves) go in ``STEPS`` as
   ``(version, description, fn(connection))``; each runs once, in order, inside one transaction,
   and the version reached is recorded in ``preflab_schema``.

To change the schema: edit ``app/models.py``; if the change only adds tables/columns/indexes nothing
else is needed; otherwise append a step to ``STEPS`` with the next version number.
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import Column, Connection, Engine, Integer, MetaData, String, Table, inspect, select, text
from sqlalchemy.schema import CreateColumn
from sqlmodel import SQLModel

import app.store.models  # noqa: F401 - registers the tables on SQLModel.metadata
from app.store.engine import WRITE_OPTION

_meta = MetaData()
schema_table = Table(
    "preflab_schema",
    _meta,
    Column("id", Integer, primary_key=True),
    Column("version", Integer, nullable=False),
    Column("note", String, nullable=False, default=""),
)

#: Explicit, non-additive migrations: (version, description, fn). Version 1 is the first release.
def _first_admin(conn: Connection) -> None:
    conn.execute(text(
        "UPDATE annotators SET admin = :yes WHERE id = (SELECT min(id) FROM annotators WHERE role = 'researcher') "
        "AND NOT EXISTS (SELECT 1 FROM annotators WHERE admin = :yes)"
    ).bindparams(yes=True))  # fmt: skip


STEPS: list[tuple[int, str, Callable[[Connection], None]]] = [
    (1, "first release: tables created by the additive step", lambda conn: None),
    (2, "third release: the oldest researcher is the admin (may create researchers)", _first_admin),
    (3, "issue 26: the learner's beliefs per pair (table pair_beliefs) and ix_pairs_run_gold_id, both made by the "
        "additive step", lambda conn: None),
]


def latest_version() -> int:
    """The version a fully migrated database records."""
    return max(v for v, _, _ in STEPS)


def current_version(conn: Connection) -> int:
    """The version recorded in the database (0 when it predates the version table)."""
    if not inspect(conn).has_table("preflab_schema"):
        return 0
    return conn.execute(select(schema_table.c.version).where(schema_table.c.id == 1)).scalar() or 0


def _literal(default) -> str | None:
    """SQL literal for a scalar column default, or None."""
    arg = getattr(default, "arg", None)
    if isinstance(arg, bool):
        return "1" if arg else "0"
    if isinstance(arg, int | float):
        return repr(arg)
    if isinstance(arg, str):
        return "'" + arg.replace("'", "''") + "'"
    return None


def add_missing(conn: Connection) -> list[str]:
    """Create missing tables, columns and indexes; return a description of what was added."""
    insp = inspect(conn)
    added: list[str] = []
    for table in SQLModel.metadata.sorted_tables:
        if not insp.has_table(table.name):
            table.create(conn)
            added.append(f"table {table.name}")
            continue
        have = {c["name"] for c in insp.get_columns(table.name)}
        for col in table.columns:
            if col.name in have:
                continue
            ddl = CreateColumn(col).compile(dialect=conn.dialect)
            ddl_text = str(ddl).replace(" NOT NULL", "")
            default = _literal(col.default)
            if default is not None and " DEFAULT " not in ddl_text:
                ddl_text += f" DEFAULT {default}"
            conn.execute(text(f"ALTER TABLE {table.name} ADD COLUMN {ddl_text}"))
            added.append(f"column {table.name}.{col.name}")
        have_ix = {ix["name"] for ix in insp.get_indexes(table.name)}
        for ix in table.indexes:
            if ix.name not in have_ix:
                ix.create(conn)
                added.append(f"index {ix.name}")
    return added


def migrate(engine: Engine) -> list[str]:
    """Bring the database at ``engine`` up to the latest schema; return what changed."""
    changes: list[str] = []
    with engine.connect() as plain, plain.execution_options(**{WRITE_OPTION: True}).begin():
        conn = plain
        _meta.create_all(conn)
        version = current_version(conn)
        changes += add_missing(conn)
        for v, description, fn in STEPS:
            if v > version:
                fn(conn)
                changes.append(f"step {v}: {description}")
        target = latest_version()
        if version == 0:
            conn.execute(schema_table.insert().values(id=1, version=target, note="migrated"))
        elif target != version:
            conn.execute(schema_table.update().where(schema_table.c.id == 1).values(version=target))
    return changes
