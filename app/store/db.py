"""The web app's database lifecycle: one engine per app, request-scoped read sessions, short writes.

Nothing connects at import time; ``create_app`` calls ``init_app``. The engine helpers themselves
(SQLite pragmas, write transactions) live in ``app.store.engine`` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from flask import Flask, current_app, g
from sqlalchemy import Engine
from sqlmodel import Session

# make_engine / transact re-exported: code holding ``db`` (views, CLI, tests) reaches them as ``db.x``.
from app.store.engine import make_engine, transact  # noqa: F401
from app.store.migrations import migrate

T = TypeVar("T")


def init_app(app: Flask, url: str, busy_ms: int) -> None:
    """Create the app's engine, bring the schema up to date and close sessions on teardown."""
    engine = make_engine(url, busy_ms)
    migrate(engine)
    app.extensions["preflab.engine"] = engine
    app.teardown_appcontext(_close_session)


def engine() -> Engine:
    """The current app's engine."""
    return current_app.extensions["preflab.engine"]


def session() -> Session:
    """The request's read session (deferred transaction), opened on first use."""
    if "db_session" not in g:
        g.db_session = Session(engine(), expire_on_commit=False)
    return g.db_session


def write(fn: Callable[..., T], *args, **kwargs) -> T:
    """Run a domain function in its own short write transaction on the current app's engine."""
    return transact(engine(), fn, *args, **kwargs)


def _close_session(_exc: BaseException | None = None) -> None:
    s = g.pop("db_session", None)
    if s is not None:
        s.close()
