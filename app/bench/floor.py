"""The label path against the web framework's floor (issue 28): ``python -m app.bench.floor [--db pg]``.

The floor is the least a Flask + SQLAlchemy app can do for one answered pair: a session cookie naming
the annotator, ``GET /next`` claiming the first free pair in one transaction (one conditional UPDATE),
``POST /label`` inserting the label and counting it in another (an UPDATE and an INSERT). PrefLab's own
path (``/api/pairs/next`` and ``/api/pairs/<id>/label``, login guard, CSRF, qualification, gold draw,
signed clip URLs) runs beside it, in the same process and sitting, through Flask's test client on the same
kind of database, interleaved in blocks so drift in the machine's speed falls on both alike. Prints and
writes (``--out``) CPU per answered pair, statements per answered pair, and their ratios.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from contextlib import ExitStack
from datetime import datetime, timedelta, timezone
from pathlib import Path

from flask import Flask, abort, jsonify, request, session
from sqlalchemy import (
    Column,
    DateTime,
    Engine,
    Integer,
    MetaData,
    String,
    Table,
    UniqueConstraint,
    bindparam,
    event,
    insert,
    or_,
    select,
    update,
)

from app import create_app
from app.bench.labels import _seed
from app.config import Settings
from app.store import db
from app.store.engine import WRITE_OPTION, make_engine
from app.store.users import create_user

_meta = MetaData()
_pairs = Table("floor_pairs", _meta, Column("id", String, primary_key=True), Column("created_at", DateTime),
               Column("labels_count", Integer), Column("labels_wanted", Integer), Column("reserved_by", Integer),
               Column("reserved_until", DateTime))  # fmt: skip
_labels = Table("floor_labels", _meta, Column("id", Integer, primary_key=True, autoincrement=True),
                Column("pair_id", String), Column("annotator_id", Integer), Column("choice", String),
                Column("created_at", DateTime), UniqueConstraint("pair_id", "annotator_id"))  # fmt: skip


def floor_app(engine: Engine, n_pairs: int) -> Flask:
    """The minimal app: the same work per answered pair, nothing else."""
    _meta.drop_all(engine)
    _meta.create_all(engine)
    now = datetime.now(timezone.utc)
    with engine.begin() as conn:
        conn.execute(insert(_pairs), [{"id": f"f-{i:06d}", "created_at": now + timedelta(microseconds=i),
                                       "labels_count": 0, "labels_wanted": 1} for i in range(n_pairs)])  # fmt: skip
    app = Flask("floor")
    app.secret_key = "floor"
    writes = engine.execution_options(**{WRITE_OPTION: True})
    free = or_(_pairs.c.reserved_by.is_(None), _pairs.c.reserved_until < bindparam("now", type_=DateTime()))
    pick = (select(_pairs.c.id).where(_pairs.c.labels_count < _pairs.c.labels_wanted, free)
            .order_by(_pairs.c.created_at).limit(1))  # fmt: skip
    if engine.dialect.name == "postgresql":
        pick = pick.with_for_update(skip_locked=True)
    # built once, as PrefLab's hot statements are: the floor is a careful minimal app
    claim = (update(_pairs).where(_pairs.c.id == pick.scalar_subquery())
             .values(reserved_by=bindparam("uid"), reserved_until=bindparam("until", type_=DateTime()))
             .returning(_pairs.c.id))  # fmt: skip
    count = (update(_pairs).where(_pairs.c.id == bindparam("pid"), _pairs.c.reserved_by == bindparam("uid"))
             .values(labels_count=_pairs.c.labels_count + 1, reserved_by=None, reserved_until=None))  # fmt: skip
    add = insert(_labels).values(pair_id=bindparam("pid"), annotator_id=bindparam("uid"),
                                 choice=bindparam("choice"), created_at=bindparam("now", type_=DateTime()))  # fmt: skip

    @app.post("/login")
    def login():
        session["uid"] = int(request.form["uid"])
        return "", 204

    @app.get("/next")
    def next_pair():
        now = datetime.now(timezone.utc)
        with writes.begin() as conn:
            row = conn.execute(claim, {"uid": session["uid"], "now": now, "until": now + timedelta(seconds=60)}).first()
        return (jsonify(pair_id=row[0]), 200) if row else ("", 204)

    @app.post("/label/<pair_id>")
    def label(pair_id: str):
        uid, now = session["uid"], datetime.now(timezone.utc)
        with writes.begin() as conn:
            if conn.execute(count, {"pid": pair_id, "uid": uid}).rowcount != 1:
                abort(409)
            conn.execute(add, {"pid": pair_id, "uid": uid, "choice": request.json["choice"], "now": now})
        return jsonify(pair_id=pair_id), 201

    return app


def _preflab_client(app):
    """A test client logged in through PrefLab's form, and the page's CSRF token."""
    pw = db.transact(app.extensions["preflab.engine"], create_user, "floor", "annotator")
    c = app.test_client()
    token = re.search(r'name="csrf_token" value="([^"]+)"', c.get("/login").get_data(as_text=True)).group(1)
    c.post("/login", data={"username": "floor", "password": pw, "csrf_token": token})
    return c, re.search(r'name="csrf-token" content="([^"]+)"', c.get("/").get_data(as_text=True)).group(1)


def _answer_preflab(c, token: str) -> None:
    pid = c.get("/api/pairs/next").get_json()["pair_id"]
    r = c.post(f"/api/pairs/{pid}/label", json={"choice": "left", "response_ms": 900}, headers={"X-CSRFToken": token})
    assert r.status_code == 201, r.data


def _answer_floor(c) -> None:
    pid = c.get("/next").get_json()["pair_id"]
    assert c.post(f"/label/{pid}", json={"choice": "left"}).status_code == 201


def _counter(engine: Engine) -> list[int]:
    seen = [0]
    event.listen(engine, "before_cursor_execute", lambda *_: seen.__setitem__(0, seen[0] + 1))
    return seen


def run(answers: int = 1500, db_url: str | None = None, block: int = 50) -> dict:
    """CPU and statements per answered pair, PrefLab's path and the floor's, interleaved in blocks."""
    with ExitStack() as stack:
        inst = Path(tempfile.mkdtemp(prefix="preflab-floor-"))
        if db_url == "pg":
            from app.bench.pg import temporary_postgres

            db_url = stack.enter_context(temporary_postgres())
        url = db_url or f"sqlite:///{inst / 'preflab.sqlite'}"
        app = create_app(Settings(instance_path=inst, secret_key="floor", database_url=url))
        engine = app.extensions["preflab.engine"]
        _seed(engine, answers + 2 * block)
        floor_engine = make_engine(url if db_url else f"sqlite:///{inst / 'floor.sqlite'}")
        fapp = floor_app(floor_engine, answers + 2 * block)
        pc, token = _preflab_client(app)
        fc = fapp.test_client()
        fc.post("/login", data={"uid": 1})
        for _ in range(block):  # warm both: compiled statement caches, pools, first requests
            _answer_preflab(pc, token)
            _answer_floor(fc)
        counted = {"preflab": _counter(engine), "floor": _counter(floor_engine)}  # each engine its own
        cpu = {"preflab": 0.0, "floor": 0.0}
        before = {k: v[0] for k, v in counted.items()}
        for _ in range(answers // block):
            for name, one in (("preflab", lambda: _answer_preflab(pc, token)), ("floor", lambda: _answer_floor(fc))):
                t0 = time.process_time()
                for _ in range(block):
                    one()
                cpu[name] += time.process_time() - t0
        n = (answers // block) * block
        stmts = {k: (counted[k][0] - before[k]) / n for k in counted}
        dialect = engine.dialect.name
        engine.dispose()
        floor_engine.dispose()
    out = {
        "database": dialect,
        "answers": n,
        "cpu_ms_per_answer": {k: round(v / n * 1000, 2) for k, v in cpu.items()},
        "statements_per_answer": {k: round(v, 2) for k, v in stmts.items()},
    }
    out["cpu_ratio"] = round(cpu["preflab"] / cpu["floor"], 2)
    out["statements_ratio"] = round(stmts["preflab"] / stmts["floor"], 2)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--answers", type=int, default=1500)
    ap.add_argument("--db", default=None, help="SQLAlchemy URL, or 'pg' for a throwaway PostgreSQL")
    ap.add_argument("--out", type=Path, default=None, help="folder for floor_<database>.json")
    args = ap.parse_args()
    result = run(args.answers, args.db)
    print(json.dumps(result, indent=2))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"floor_{result['database']}.json").write_text(json.dumps(result, indent=2) + "\n")
