"""The same app on a real PostgreSQL server started by the test run (RELIABILITY 10 and 17 on Postgres).

Skipped when no PostgreSQL binaries (``initdb``) or no psycopg driver are installed.
"""

from __future__ import annotations

import shutil
import uuid

import pytest
from sqlalchemy import text

from app import create_app
from app.bench.pg import pg_binary, temporary_postgres
from app.config import Settings
from app.store.engine import make_engine, transact
from app.store.users import create_user
from tests.app.conftest import claim_all


@pytest.fixture(scope="module")
def pg_server():
    pytest.importorskip("psycopg")
    if not (pg_binary("initdb") and pg_binary("pg_ctl")):
        pytest.skip("PostgreSQL binaries not installed")
    with temporary_postgres(fsync=False) as url:
        yield url


@pytest.fixture
def pg_url(pg_server):
    """A fresh database per test on the shared server."""
    name = "t" + uuid.uuid4().hex[:10]
    admin = make_engine(pg_server).execution_options(isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f"CREATE DATABASE {name}"))
    yield pg_server.rsplit("/", 1)[0] + "/" + name
    with admin.connect() as c:
        c.execute(text(f"DROP DATABASE {name} WITH (FORCE)"))
    admin.dispose()


def test_app_labels_on_postgres(pg_url, tmp_path, auth_helpers, pair_inserter):
    """Claim, label, repeat → 409, export → import round trip, all on Postgres."""
    login, csrf_of = auth_helpers
    from datetime import datetime, timezone

    from sqlmodel import Session

    from app.store.datasets import export_lines, import_jsonl

    app = create_app(Settings(instance_path=tmp_path, secret_key="k", database_url=pg_url))
    engine = app.extensions["preflab.engine"]
    ids = pair_inserter(engine, 2, datetime.now(timezone.utc))
    password = transact(engine, create_user, "ann", "annotator")
    c = app.test_client()
    assert login(c, type("A", (), {"name": "ann", "password": password})).status_code == 302
    token = csrf_of(c)
    for pid in ids:
        assert c.get("/api/pairs/next").get_json()["pair_id"] == pid
        r = c.post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers={"X-CSRFToken": token})
        assert r.status_code == 201
    assert (
        c.post(
            f"/api/pairs/{ids[0]}/label", json={"choice": "left"}, headers={"X-CSRFToken": token}
        ).status_code
        == 409
    )
    with Session(engine) as s:
        text_out = "".join(export_lines(s))
    other_url = pg_url  # re-import into the same database: idempotent, adds nothing
    result = import_jsonl(engine, text_out.splitlines())
    assert (result.pairs_added, result.labels_added) == (0, 0)
    fresh = text_out.replace("run1-q", "copy-q")
    assert import_jsonl(engine, fresh.splitlines()).labels_added == 2
    with Session(engine) as s:
        assert "".join(export_lines(s)).count("\n") == 4
    assert other_url
    engine.dispose()


def test_barrier_claims_distinct_on_postgres(pg_url, pair_inserter):
    """RELIABILITY 10 on Postgres: FOR UPDATE SKIP LOCKED + conditional UPDATE under a barrier."""
    from datetime import datetime, timezone

    from sqlmodel import Session

    from app.store.migrations import migrate
    from app.store.models import Annotator

    engine = make_engine(pg_url)
    migrate(engine)
    now = datetime.now(timezone.utc)
    pair_inserter(engine, 6, now)
    n = 10
    with Session(engine) as s:
        users = [Annotator(name=f"u{i}") for i in range(n)]
        s.add_all(users)
        s.commit()
        uids = [u.id for u in users]
    got = claim_all(engine, uids, now)
    won = [p for p in got.values() if p]
    assert len(won) == 6 and len(set(won)) == 6
    engine.dispose()


def test_processes_starting_at_once_make_one_first_researcher(pg_url):
    """Issue 13: web processes starting together on an empty database create one researcher, not two."""
    import threading

    from sqlalchemy import func, select
    from sqlmodel import Session

    from app.runtime.serve import ensure_researcher
    from app.store.migrations import migrate
    from app.store.models import Annotator

    engine = make_engine(pg_url)
    migrate(engine)
    n = 8
    barrier, got, errors = threading.Barrier(n), [], []

    def start():
        barrier.wait()
        try:
            got.append(transact(engine, ensure_researcher))
        except Exception as exc:  # noqa: BLE001 - a crash of a starting process is the failure
            errors.append(repr(exc))

    threads = [threading.Thread(target=start) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(got) == n and sum(p is not None for p in got) == 1
    with Session(engine) as s:
        assert s.exec(select(func.count()).select_from(Annotator).where(Annotator.role == "researcher")).one() == (1,)
    engine.dispose()


def test_processes_take_the_time_from_the_database_server(pg_url, tmp_path):
    """Issue 13: leases and reservations use the database's clock, so hosts whose clocks differ agree.
    Here: the clock the app, the learner and the render workers get reads the server's CURRENT_TIMESTAMP."""
    from datetime import datetime, timezone

    from sqlalchemy import text as sql

    from app.config import utcnow
    from app.store.engine import database_clock

    engine = make_engine(pg_url)
    with engine.connect() as c:  # this host's clock may be wrong (below: years off); the server's counts
        server = c.execute(sql("SELECT CURRENT_TIMESTAMP")).scalar_one()
    skewed = lambda: datetime.now(timezone.utc).replace(year=2000)  # noqa: E731 - a wrong local clock
    clock = database_clock(engine, skewed)
    got = clock()
    assert got.tzinfo is not None and abs((got - server).total_seconds()) < 5 and got.year != 2000
    app = create_app(Settings(instance_path=tmp_path, secret_key="k", database_url=pg_url))
    assert app.config["PREFLAB"].clock is not utcnow and abs((app.config["PREFLAB"].clock() - got).total_seconds()) < 5
    sqlite = make_engine(f"sqlite:///{tmp_path / 'x.sqlite'}")
    assert database_clock(sqlite, skewed) is skewed  # SQLite lives on this host: its clock is the host's
    engine.dispose()
    sqlite.dispose()
    app.extensions["preflab.engine"].dispose()


def test_a_clip_rendered_on_one_host_is_served_by_another(pg_url, tmp_path, clip_files, auth_helpers, pair_inserter):
    """Issue 13: render and web processes share only the database. The worker's finish stores the clips
    with the pair's ready mark; a web process with an empty media folder serves them, ranges included."""
    from datetime import datetime, timezone

    from sqlalchemy import update
    from sqlmodel import Session

    from app.render.worker import finish_pair
    from app.store.models import Clip, Pair

    login, _ = auth_helpers
    render_media, web_media = tmp_path / "render-host", tmp_path / "web-host"
    render_media.mkdir()
    for p in clip_files:
        shutil.copy(p, render_media / p.name)
    web = create_app(Settings(instance_path=tmp_path / "web", secret_key="k", database_url=pg_url,
                              media_dir=web_media))  # fmt: skip
    engine = web.extensions["preflab.engine"]
    (pid,) = pair_inserter(engine, 1, datetime.now(timezone.utc))
    with Session(engine) as s:  # as a render worker's claim leaves it
        s.exec(update(Pair).where(Pair.id == pid).values(render_status="rendering", render_worker="w",
                                                          left_clip=None, right_clip=None))  # fmt: skip
        s.commit()
    names = {"left_clip": "a.mp4", "right_clip": "b.mp4"}
    assert transact(engine, finish_pair, pid, "w", names, 30, render_media, ["a.mp4", "b.mp4"])
    with Session(engine) as s:
        assert s.get(Pair, pid).render_status == "ready" and s.get(Clip, "a.mp4").data == clip_files[0].read_bytes()
    password = transact(engine, create_user, "res", "researcher")  # file names: researchers only
    c = web.test_client()
    assert login(c, type("A", (), {"name": "res", "password": password})).status_code == 302
    assert not (web_media / "a.mp4").exists()
    with c.get("/media/a.mp4") as r:
        assert r.status_code == 200 and r.data == clip_files[0].read_bytes()
    with c.get("/media/b.mp4", headers={"Range": "bytes=0-99"}) as part:
        assert part.status_code == 206 and part.data == clip_files[1].read_bytes()[:100]
    assert (web_media / "a.mp4").exists()  # kept here from now on
    assert c.get("/media/nope.mp4").status_code == 404
    engine.dispose()


def test_web_processes_on_two_hosts_share_sessions_and_side_draws(pg_url, tmp_path, auth_helpers):
    """Issue 13: two web apps with their own instance folders (two hosts) and one database: a login on
    one is a login on the other, and a pair is shown with the same sides by both (RELIABILITY 29)."""
    import threading

    from app.store.queries import shown_swapped
    from app.store.shared import shared_secret

    login, _ = auth_helpers
    a = create_app(Settings(instance_path=tmp_path / "host-a", database_url=pg_url))
    b = create_app(Settings(instance_path=tmp_path / "host-b", database_url=pg_url))
    key = a.config["PREFLAB"].secret_key
    assert key == b.config["PREFLAB"].secret_key == a.config["SECRET_KEY"] == b.config["SECRET_KEY"]
    assert not (tmp_path / "host-a" / "secret_key").exists()  # no per-host file
    assert [shown_swapped(key, 7, f"p{i}") for i in range(20)] == \
        [shown_swapped(b.config["PREFLAB"].secret_key, 7, f"p{i}") for i in range(20)]
    engine = a.extensions["preflab.engine"]
    password = transact(engine, create_user, "ann", "annotator")
    ca = a.test_client()
    assert login(ca, type("A", (), {"name": "ann", "password": password})).status_code == 302
    cookie = ca.get_cookie("preflab_session")
    cb = b.test_client()
    cb.set_cookie("preflab_session", cookie.value)
    assert cb.get("/api/me/progress").status_code == 200  # signed on host A, accepted on host B
    got, barrier = [], threading.Barrier(6)

    def start():
        barrier.wait()
        got.append(shared_secret(engine))

    threads = [threading.Thread(target=start) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert set(got) == {key}
    for app in (a, b):
        app.extensions["preflab.engine"].dispose()


def test_a_write_after_the_server_dropped_every_connection_succeeds(pg_url):
    """No pre-ping (a round trip per checkout): a restarted server's dead connections fail once, the
    pool is discarded, and ``transact`` retries on a fresh connection."""
    from sqlmodel import Session, select

    from app.store.migrations import migrate
    from app.store.models import Annotator

    engine = make_engine(pg_url)
    migrate(engine)
    transact(engine, create_user, "before", "annotator")
    admin = make_engine(pg_url).execution_options(isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        sql = ("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
               "WHERE datname = current_database() AND pid <> pg_backend_pid()")
        dropped = c.execute(text(sql)).scalar_one()
    assert dropped >= 1  # the engine's pooled connection is now dead
    transact(engine, create_user, "after", "annotator")
    with Session(engine) as s:
        assert sorted(s.exec(select(Annotator.name)).all()) == ["after", "before"]
    engine.dispose()
    admin.dispose()
