"""The web app's database lifecycle: one engine per app, request-scoped read sessions, short writes.

Nothing connects at import time; ``create_app`` calls ``init_app``. The engine helpers themselves
(SQLite pragmas, write transactions) live in ``app.store.engine`` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from flask import Flask, current_app, g
from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError
from sqlmodel import Session

# make_engine / transact re-exported: code holding ``db`` (views, CLI, tests) reaches them as ``db.x``.
from app.store.engine import (  # noqa: F401
    LATER_WRITE_OPTION,
    LOCK_RETRIES,
    WRITE_OPTION,
    is_locked,
    make_engine,
    start_write,
    transact,
)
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


def writes(view: Callable[..., T]) -> Callable[..., T]:
    """Mark a view whose one ``write`` should share the request's connection: the login guard then opens
    the request's session for that write (``begin_write``), so its account read and the view's write
    cost one connection and one ``BEGIN``, not two (the label path's hot views)."""
    view.preflab_writes = True  # type: ignore[attr-defined]
    return view


def begin_write() -> None:
    """Open the request's session for the next ``write`` to run in and commit. On SQLite the write's
    ``BEGIN IMMEDIATE`` waits for that ``write``: what the request reads before it (the account) runs as
    single statements outside the write lock, which one process's writers take in turn (issue 28:
    holding it across the login guard made the lock, not the CPU, bound a process at ~100 labels/s)."""
    if "db_session" in g:
        return
    for attempt in range(2):
        s = Session(engine(), expire_on_commit=False)
        try:
            s.connection(execution_options={LATER_WRITE_OPTION: True})
        except DBAPIError as exc:
            s.close()
            if exc.connection_invalidated and attempt == 0:
                continue
            raise
        g.db_session, g.db_write_open = s, True
        return


def write(fn: Callable[..., T], *args, **kwargs) -> T:
    """Run a domain function in a short write transaction on the current app's engine, committed before
    it returns: the request's own (``begin_write``) the first time, else a transaction of its own."""
    if g.pop("db_write_open", False):
        s = g.db_session
        try:
            start_write(s.connection())
            out = fn(s, *args, **kwargs)
            s.commit()
            return out
        except DBAPIError as exc:
            s.rollback()
            if exc.connection_invalidated or is_locked(exc):  # as ``transact`` would: once more, on its own
                return transact(engine(), fn, *args, **kwargs)
            raise
        except BaseException:
            s.rollback()
            raise
    return transact(engine(), fn, *args, **kwargs)


def _close_session(_exc: BaseException | None = None) -> None:
    g.pop("db_write_open", None)
    s = g.pop("db_session", None)
    if s is not None:
        s.close()
