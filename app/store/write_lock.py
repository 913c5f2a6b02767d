"""One SQLite writer at a time inside a process, queued on a lock instead of SQLite's busy handler.

SQLite lets one write transaction run at a time. Threads of one process that collide on ``BEGIN
IMMEDIATE`` wait in SQLite's busy handler, which sleeps in coarse steps (1, 2, 5, 10 … 100 ms) and so
leaves the write lock idle long after its holder committed: under 48 saturating annotators, one web
process spent 25 ms of wall time per ``BEGIN IMMEDIATE`` waiting, for a transaction of ~3 ms (issue 28).
Here every connection of an engine takes the engine's ``threading.Lock`` before ``BEGIN IMMEDIATE`` and
gives it back when that transaction ends: a waiting thread starts the moment the holder commits.

The lock lives with the DBAPI connection (a ``sqlite3.Connection`` subclass made by ``connection_class``),
taken in the engine's ``begin`` event (``take_write_lock``), so every way a transaction ends gives it
back: ``commit``, ``rollback`` (SQLAlchemy's reset on return to the pool included), ``close`` (an
invalidated or disposed connection) and, last, the object's finalizer.
Waiting is bounded by the busy timeout; past it, the same "database is locked" error SQLite would raise,
so the existing retries apply. Other processes (the learner, render workers) still meet this one at
SQLite's own lock, through ``busy_timeout``.
"""

from __future__ import annotations

import sqlite3
import threading


class WriteLock:
    """An engine's in-process writer lock, with how long a writer may wait for it (the busy timeout)."""

    def __init__(self, timeout_s: float) -> None:
        self.lock = threading.Lock()
        self.timeout_s = timeout_s

    def acquire(self) -> None:
        """Wait for the lock, at most the busy timeout; then fail as a locked database does."""
        if not self.lock.acquire(timeout=self.timeout_s):
            raise sqlite3.OperationalError("database is locked (waited for this process's other writers)")

    def release(self) -> None:
        self.lock.release()


def connection_class(write_lock: WriteLock) -> type[sqlite3.Connection]:
    """A ``sqlite3.Connection`` class (``sqlite3.connect(factory=...)``) whose connections share
    ``write_lock``: ``take_write_lock`` takes it, the end of that transaction gives it back."""

    shared = write_lock  # the class body cannot see the argument under the attribute's own name

    class LockedConnection(sqlite3.Connection):
        write_lock: WriteLock = shared  # for a look from outside (tests); the methods use the closure
        _holds_write = False

        def take_write_lock(self) -> None:
            """Wait until this process's other writers are done (before this connection's ``BEGIN
            IMMEDIATE``); held until the transaction ends."""
            if not self._holds_write:
                write_lock.acquire()
                self._holds_write = True

        def give_back_write_lock(self) -> None:
            """Give the lock back now (a ``BEGIN IMMEDIATE`` that failed: no transaction to end)."""
            self._give_back()

        def _give_back(self) -> None:
            if self._holds_write:
                self._holds_write = False
                write_lock.release()

        def commit(self) -> None:
            try:
                super().commit()
            finally:
                if not self.in_transaction:  # a COMMIT that failed leaves the transaction to a rollback
                    self._give_back()

        def rollback(self) -> None:
            try:
                super().rollback()
            finally:
                self._give_back()

        def close(self) -> None:
            try:
                super().close()
            finally:
                self._give_back()

        def __del__(self) -> None:  # a connection dropped without close (it should not be): never strand the lock
            self._give_back()

    return LockedConnection
