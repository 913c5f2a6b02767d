"""Engines and write transactions: SQLite pragmas, ``BEGIN IMMEDIATE`` writes, retries when locked.

SQLite gets WAL, a busy timeout, ``foreign_keys=ON`` and ``BEGIN IMMEDIATE`` for write transactions
(SQLAlchemy's pysqlite recipe), so a writer takes the lock up front instead of failing on upgrade.
No Flask here: the learner process, render workers and the CLI use these directly.
"""

from __future__ import annotations

import os
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timedelta, timezone
from typing import TypeVar

from sqlalchemy import Engine, event, text
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.pool import StaticPool
from sqlmodel import Session, create_engine

from app.store.write_lock import WriteLock, connection_class

T = TypeVar("T")


WRITE_OPTION = "preflab_write"
#: A connection whose write starts later (``start_write``): on SQLite nothing is begun until then, so what
#: it reads first runs as single statements outside the write lock (the login guard's account read).
LATER_WRITE_OPTION = "preflab_write_later"
LOCK_RETRIES = 4
POOL_SIZE = 20  # connections kept open per process on a server database (as many again in a burst)


def make_engine(url: str, busy_ms: int = 20_000) -> Engine:
    """An engine for ``url``; SQLite connections get the pragmas and immediate write transactions."""
    if not url.startswith("sqlite"):
        # No pre-ping: it costs a round trip per checkout (4 per label); a connection the server dropped
        # fails once instead, SQLAlchemy then discards the whole pool, and ``transact`` retries.
        # A request holds up to two connections (its read session and a write), a web process runs
        # 8 threads: a pool of 5 would open and close server connections all the time (a backend
        # process each: that churn, not the queries, was what saturated 2 cores at ~70 labels/s).
        return create_engine(url, pool_size=POOL_SIZE, max_overflow=POOL_SIZE)
    # One writer lock per engine: its threads queue for BEGIN IMMEDIATE in order (app.store.write_lock).
    factory = connection_class(WriteLock(busy_ms / 1000))
    kwargs: dict = {"connect_args": {"check_same_thread": False, "timeout": busy_ms / 1000, "factory": factory}}
    if url in ("sqlite://", "sqlite:///:memory:"):
        kwargs["poolclass"] = StaticPool
    engine = create_engine(url, **kwargs)
    if engine.url.database not in (None, "", ":memory:"):
        private_file(engine.url.database)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):  # noqa: ANN001 - DBAPI objects
        dbapi_conn.isolation_level = None  # let SQLAlchemy's "begin" event emit BEGIN itself
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={int(busy_ms)}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):  # noqa: ANN001
        options = conn.get_execution_options()
        if options.get(WRITE_OPTION, False):
            start_write(conn)
        elif not options.get(LATER_WRITE_OPTION, False):
            conn.exec_driver_sql("BEGIN")

    return engine


def start_write(conn) -> None:  # noqa: ANN001 - a SQLAlchemy Connection
    """``BEGIN IMMEDIATE`` on a SQLite connection, once this process's other writers are done (the
    engine's writer lock, ``app.store.write_lock``); nothing on another database. Waiting past the busy
    timeout fails as SQLite's own "database is locked" does, for the retries of ``transact``."""
    if conn.dialect.name != "sqlite":
        return
    dbapi_conn = conn.connection.dbapi_connection
    try:
        dbapi_conn.take_write_lock()
    except sqlite3.OperationalError as exc:
        raise OperationalError("BEGIN IMMEDIATE", None, exc) from None
    try:
        conn.exec_driver_sql("BEGIN IMMEDIATE")
    except BaseException:
        dbapi_conn.give_back_write_lock()
        raise


def private_file(path: str) -> None:
    """Create the SQLite file ``path`` readable by this user only (0600), or make an existing one so:
    it holds password hashes and every label, and SQLite gives its WAL and SHM files the same mode
    (RELIABILITY 39)."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        for name in (path, f"{path}-wal", f"{path}-shm"):
            if os.path.exists(name) and os.stat(name).st_mode & 0o077:
                os.chmod(name, 0o600)
    except FileNotFoundError:
        pass  # no such folder: SQLite says so when it first connects, as before


@contextmanager
def write_session(engine: Engine) -> Iterator[Session]:
    """A session whose transaction is a write (``BEGIN IMMEDIATE`` on SQLite); commits on success."""
    with Session(engine, expire_on_commit=False) as session:
        session.connection(execution_options={WRITE_OPTION: True})
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise


def is_locked(exc: BaseException) -> bool:
    """True for SQLite's transient "database is locked/busy" errors."""
    msg = str(getattr(exc, "orig", exc)).lower()
    return isinstance(exc, OperationalError) and ("locked" in msg or "busy" in msg)


def transact(engine: Engine, fn: Callable[..., T], *args, **kwargs) -> T:
    """Run ``fn(session, *args, **kwargs)`` in one write transaction, retrying a few times if locked
    (SQLite) or once on a connection the server had dropped (a restarted PostgreSQL)."""
    for attempt in range(LOCK_RETRIES):
        try:
            with write_session(engine) as session:
                return fn(session, *args, **kwargs)
        except DBAPIError as exc:
            if exc.connection_invalidated and attempt == 0:
                continue
            if not is_locked(exc) or attempt == LOCK_RETRIES - 1:
                raise
            time.sleep(0.05 * (2**attempt) * (1 + random.random()))
    raise AssertionError("unreachable")


def database_clock(engine: Engine, fallback: Callable[[], datetime], resync_s: float = 30.0) -> Callable[[], datetime]:
    """A clock that follows the database server's time (aware UTC), so processes on hosts whose clocks
    differ by a few seconds agree on leases and reservations; for SQLite, which lives on this host,
    ``fallback`` itself (the host's clock). The server is asked every ``resync_s`` seconds, not on
    every call: its offset from ``fallback`` is kept (a query per request cost two round trips)."""
    if engine.dialect.name == "sqlite":
        return fallback
    synced: list = [None, 0.0]  # [offset from fallback, monotonic time of the last sync]

    def sync() -> timedelta:
        with engine.connect() as conn:
            before = fallback()
            value = conn.execute(text("SELECT CURRENT_TIMESTAMP")).scalar_one()
            after = fallback()
        server = value.astimezone(timezone.utc) if value.tzinfo else value.replace(tzinfo=timezone.utc)
        offset = server - (before + (after - before) / 2)  # the server read mid-way through the round trip
        synced[:] = [offset, time.monotonic()]
        return offset

    def now() -> datetime:
        offset, at = synced
        if offset is None or time.monotonic() - at > resync_s:
            offset = sync()
        return fallback() + offset

    return now
