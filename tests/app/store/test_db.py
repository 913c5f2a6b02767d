"""The database under load: pragmas, immediate writes, claims under a barrier, a writing learner,
migrations that keep labels (RELIABILITY 10, 16, 17)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import threading

from sqlalchemy import inspect, text
from sqlmodel import Session

from app.store.engine import make_engine, write_session
from app.store.migrations import current_version, latest_version, migrate
from app.store.models import Label, Metric
from tests.app.conftest import claim_all


def test_sqlite_pragmas(engine):
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 15_000
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_write_sessions_begin_immediate(engine, add_pairs):
    """A write transaction holds the lock from its first statement: a raw writer must wait."""
    add_pairs(1)
    path = engine.url.database
    with write_session(engine) as s:
        s.exec(text("SELECT 1"))  # BEGIN IMMEDIATE already took the RESERVED lock
        other = sqlite3.connect(path, timeout=0.1, isolation_level=None)
        try:
            other.execute("BEGIN IMMEDIATE")
            raise AssertionError("second writer got the lock")
        except sqlite3.OperationalError as exc:
            assert "locked" in str(exc)
        finally:
            other.close()


def test_foreign_keys_enforced(engine):
    import pytest
    from sqlalchemy.exc import IntegrityError

    with pytest.raises(IntegrityError), write_session(engine) as s:
        s.add(Label(pair_id="nope", choice="left"))


def test_barrier_claims_get_distinct_pairs(engine, add_pairs, make_user, clock):
    """RELIABILITY 10: N threads behind a barrier → N distinct pairs; with fewer pairs, no pair twice."""
    n = 8
    add_pairs(n + 2)
    uids = [_uid(engine, make_user(f"t{i}").name) for i in range(n)]
    got = claim_all(engine, uids, clock.now)
    assert None not in got.values() and len(set(got.values())) == n
    add_pairs(3, run_id="run2")
    uids2 = [_uid(engine, make_user(f"u{i}").name) for i in range(n)]
    got2 = claim_all(engine, uids2, clock.now)
    won = [p for p in got2.values() if p is not None]
    assert len(won) == 5 and len(set(won)) == 5  # 2 left over from run1 + 3 new, each handed out once


def _uid(engine, name):
    from sqlalchemy import select

    from app.store.models import Annotator

    with Session(engine) as s:
        return s.exec(select(Annotator.id).where(Annotator.name == name)).scalar_one()


LEARNER = textwrap.dedent(
    """
    import sys, time
    from app.store.engine import make_engine, transact
    from app.store.models import Metric
    engine = make_engine(sys.argv[1])
    def put(s, i):
        s.add(Metric(run_id="run1", env_step=i, labels_used=0, episode_return=float(i)))
    i = 0
    end = time.time() + float(sys.argv[2])
    while time.time() < end:
        transact(engine, put, i)
        i += 1
    print(i)
    """
)


def test_learner_writing_while_annotators_label(app, engine, add_pairs, client_as, send, rows):
    """RELIABILITY 16: a learner subprocess inserts metrics in a loop; labels still all land, no 5xx."""
    n_clients, per_client = 4, 5
    add_pairs(n_clients * per_client)
    clients = [client_as(name=f"w{i}") for i in range(n_clients)]
    learner = subprocess.Popen(
        [sys.executable, "-c", LEARNER, str(engine.url), "4"], stdout=subprocess.PIPE, text=True
    )
    statuses: list[int] = []
    lock = threading.Lock()

    def annotate(c):
        for _ in range(per_client):
            r = c.get("/api/pairs/next")
            codes = [r.status_code]
            if r.status_code == 200:
                codes.append(
                    send(c, f"/api/pairs/{r.get_json()['pair_id']}/label", {"choice": "left"}).status_code
                )
            with lock:
                statuses.extend(codes)

    threads = [threading.Thread(target=annotate, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out, _ = learner.communicate(timeout=60)
    assert learner.returncode == 0 and int(out) > 10
    assert all(s < 500 for s in statuses), statuses
    assert statuses.count(201) == n_clients * per_client == rows()
    assert rows(Metric) == int(out)


OLD_SCHEMA = """
CREATE TABLE runs (id VARCHAR PRIMARY KEY, env VARCHAR NOT NULL, method VARCHAR NOT NULL,
  teacher VARCHAR NOT NULL, status VARCHAR NOT NULL, budget INTEGER NOT NULL, labels_used INTEGER NOT NULL,
  env_steps INTEGER NOT NULL, config_json VARCHAR NOT NULL, error VARCHAR, created_at DATETIME NOT NULL,
  updated_at DATETIME NOT NULL);
CREATE TABLE annotators (id INTEGER PRIMARY KEY, name VARCHAR NOT NULL UNIQUE, role VARCHAR NOT NULL,
  password_hash VARCHAR NOT NULL, created_at DATETIME NOT NULL);
CREATE TABLE pairs (id VARCHAR PRIMARY KEY, run_id VARCHAR NOT NULL REFERENCES runs(id), env VARCHAR NOT NULL,
  segment_length INTEGER NOT NULL, payload BLOB NOT NULL, tags JSON NOT NULL, meta JSON NOT NULL,
  created_at DATETIME NOT NULL, render_status VARCHAR NOT NULL, left_clip VARCHAR, right_clip VARCHAR,
  labels_wanted INTEGER NOT NULL, labels_count INTEGER NOT NULL, reserved_by INTEGER,
  reserved_until DATETIME);
CREATE TABLE labels (id INTEGER PRIMARY KEY, pair_id VARCHAR NOT NULL REFERENCES pairs(id),
  annotator_id INTEGER REFERENCES annotators(id), source VARCHAR NOT NULL, choice VARCHAR NOT NULL,
  created_at DATETIME NOT NULL, UNIQUE (pair_id, annotator_id));
INSERT INTO runs VALUES ('old', 'walker_walk', 'pebble', 'human', 'stopped', 10, 2, 500, '{}', NULL,
  '2026-01-01 00:00:00', '2026-01-01 00:00:00');
INSERT INTO annotators VALUES (1, 'ann', 'annotator', '', '2026-01-01 00:00:00');
INSERT INTO pairs VALUES ('p1', 'old', 'walker_walk', 8, x'00', '[]', '{}', '2026-01-01 00:00:00', 'ready',
  'a.mp4', 'b.mp4', 1, 1, NULL, NULL);
INSERT INTO pairs VALUES ('p2', 'old', 'walker_walk', 8, x'00', '[]', '{}', '2026-01-01 00:00:00', 'ready',
  'a.mp4', 'b.mp4', 1, 1, NULL, NULL);
INSERT INTO labels VALUES (1, 'p1', 1, 'human', 'left', '2026-01-01 00:00:01');
INSERT INTO labels VALUES (2, 'p2', 1, 'human', 'equal', '2026-01-01 00:00:02');
"""


def test_migrating_an_old_database_keeps_labels(tmp_path):
    """RELIABILITY 17 (migration half): an old schema is upgraded in place; its labels are all there."""
    path = tmp_path / "old.sqlite"
    con = sqlite3.connect(path)
    con.executescript(OLD_SCHEMA)
    con.close()
    engine = make_engine(f"sqlite:///{path}")
    changes = migrate(engine)
    assert "column labels.response_ms" in changes and "table metrics" in changes
    assert "column pairs.left_clip_webm" in changes and "column pairs.render_attempts" in changes
    assert "column runs.campaign" in changes and "column pairs.scene" in changes  # issue 27, additive
    with engine.connect() as conn:
        assert current_version(conn) == latest_version()
        rows = conn.exec_driver_sql("SELECT pair_id, choice, response_ms FROM labels ORDER BY id").all()
        assert rows == [("p1", "left", None), ("p2", "equal", None)]
        assert conn.exec_driver_sql("SELECT render_attempts FROM pairs WHERE id='p1'").scalar() == 0
        assert conn.exec_driver_sql("SELECT scene FROM pairs WHERE id='p1'").scalar() is None  # the run's seed's
        assert set(conn.exec_driver_sql("SELECT campaign FROM runs").scalars()) == {0}  # old runs have learners
    cols = {c["name"] for c in inspect(engine).get_columns("pairs")}
    assert {"shown_at", "fps", "render_lease_until"} <= cols
    assert migrate(engine) == []  # a second run changes nothing
    with Session(engine) as s:  # the ORM reads old rows
        assert s.get(Label, 1).choice == "left" and s.get(Label, 1).created_at.year == 2026
    engine.dispose()
