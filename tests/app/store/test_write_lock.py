"""One SQLite writer at a time inside a process (``app.store.write_lock``): every way a write ends gives
the lock back, waiters start in turn, waiting is bounded like SQLite's own busy timeout (issue 28)."""

from __future__ import annotations

import sqlite3
import threading
import time

import pytest
from sqlalchemy import text
from sqlalchemy.exc import OperationalError
from sqlmodel import Session

from app.store.engine import (
    LATER_WRITE_OPTION,
    WRITE_OPTION,
    is_locked,
    make_engine,
    start_write,
    transact,
    write_session,
)

SHORT_MS = 300  # a stranded lock would make the next write fail after this long


@pytest.fixture
def engine(tmp_path):
    eng = make_engine(f"sqlite:///{tmp_path / 'lock.sqlite'}", busy_ms=SHORT_MS)
    with eng.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE t (x INTEGER)")
    yield eng
    eng.dispose()


def _insert(s: Session, x: int) -> None:
    s.exec(text("INSERT INTO t (x) VALUES (:x)").bindparams(x=x))


def _rows(engine) -> list[int]:
    with engine.connect() as conn:
        return sorted(r[0] for r in conn.exec_driver_sql("SELECT x FROM t"))


def _lock_free(engine) -> bool:
    """Whether the engine's writer lock is free now (looked at, not taken)."""
    raw = engine.raw_connection()
    try:
        return not type(raw.dbapi_connection).write_lock.lock.locked()
    finally:
        raw.close()


def _write_from_another_thread(engine, x: int) -> BaseException | None:
    """A write of ``x`` in a thread of its own (the lock is not re-entrant: another thread must be able to
    take it); the error it met, if any."""
    err: list = [None]

    def go():
        try:
            transact(engine, _insert, x)
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            err[0] = exc

    t = threading.Thread(target=go)
    t.start()
    t.join(10)
    return err[0]


def test_an_error_inside_a_write_gives_the_lock_back(engine):
    def boom(s: Session) -> None:
        _insert(s, 1)
        raise ValueError("the domain refused")

    with pytest.raises(ValueError):
        transact(engine, boom)
    assert _lock_free(engine) and _write_from_another_thread(engine, 2) is None
    assert _rows(engine) == [2]


def test_two_threads_writing_both_commit_in_turn(engine):
    """The second writer waits on the lock (not SQLite's busy handler) and starts once the first commits."""
    first_in, let_go, order = threading.Event(), threading.Event(), []

    def first(s: Session) -> None:
        _insert(s, 1)
        first_in.set()
        let_go.wait(5)
        order.append("first commits")

    def second() -> None:
        first_in.wait(5)
        order.append("second asks")
        with write_session(engine) as s:
            order.append("second in")
            _insert(s, 2)

    engine_long = make_engine(str(engine.url))  # the default busy timeout: the wait below is not a failure
    t1 = threading.Thread(target=transact, args=(engine_long, first))
    t2 = threading.Thread(target=second)
    t1.start()
    t2.start()
    first_in.wait(5)
    time.sleep(0.1)
    let_go.set()
    t1.join(10)
    t2.join(10)
    assert order == ["second asks", "first commits", "second in"]
    assert _rows(engine) == [1, 2] and _lock_free(engine_long)
    engine_long.dispose()


def test_a_session_closed_without_commit_gives_the_lock_back(engine):
    s = Session(engine)
    s.connection(execution_options={WRITE_OPTION: True})
    _insert(s, 1)
    s.close()  # no commit: the pool's reset on return rolls back
    assert _lock_free(engine) and _write_from_another_thread(engine, 2) is None
    assert _rows(engine) == [2]


def test_an_invalidated_connection_gives_the_lock_back(engine):
    s = Session(engine)
    conn = s.connection(execution_options={WRITE_OPTION: True})
    conn.invalidate()  # the DBAPI connection is closed and dropped from the pool
    s.close()
    assert _lock_free(engine) and _write_from_another_thread(engine, 2) is None


def test_waiting_is_bounded_and_fails_as_a_locked_database(engine):
    """A writer of this process that holds on: another waits the busy timeout, then gets the error the
    retries know (``is_locked``)."""
    held, done = threading.Event(), threading.Event()

    def hold(s: Session) -> None:
        _insert(s, 1)
        held.set()
        done.wait(5)

    t = threading.Thread(target=transact, args=(engine, hold))
    t.start()
    held.wait(5)
    t0 = time.monotonic()
    with pytest.raises(OperationalError) as info, write_session(engine) as s:
        _insert(s, 2)
    assert is_locked(info.value) and time.monotonic() - t0 >= SHORT_MS / 1000 * 0.9
    done.set()
    t.join(10)
    assert _rows(engine) == [1] and _lock_free(engine)


def test_another_process_holding_sqlites_lock_leaves_ours_free(engine):
    """``BEGIN IMMEDIATE`` refused by SQLite (another process writes past the busy timeout) gives the
    in-process lock back: the next write goes through once that process is done."""
    other = sqlite3.connect(engine.url.database, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    with pytest.raises(OperationalError) as info, write_session(engine) as s:
        _insert(s, 1)
    assert is_locked(info.value)
    other.execute("ROLLBACK")
    other.close()
    assert _lock_free(engine) and _write_from_another_thread(engine, 2) is None
    assert _rows(engine) == [2]


def test_a_later_write_reads_outside_the_lock(engine):
    """``LATER_WRITE_OPTION`` (the login guard's session): its first reads take no write lock, neither
    ours nor SQLite's; ``start_write`` takes both, and the commit gives them back."""
    s = Session(engine)
    conn = s.connection(execution_options={LATER_WRITE_OPTION: True})
    assert conn.exec_driver_sql("SELECT count(*) FROM t").scalar() == 0
    assert _write_from_another_thread(engine, 1) is None  # nobody holds a write lock meanwhile
    assert _lock_free(engine)
    start_write(conn)
    assert not _lock_free(engine)
    _insert(s, 2)
    s.commit()
    s.close()
    assert _write_from_another_thread(engine, 3) is None
    assert _rows(engine) == [1, 2, 3]
