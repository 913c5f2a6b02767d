"""Load check (a benchmark, not a test): N simulated annotators on loopback for S seconds.

``python -m app.bench.labels --annotators 20 --seconds 60 --out DIR`` starts the app under waitress on a
temp SQLite file, lets each simulated annotator loop next-pair → label, and writes ``DIR/labels_load.json``
with p50/p95 latency of both calls and whether any label was lost (201 without a row) or doubled.
Saturating by default (each annotator asks again at once); ``--pace S`` has each one answer every S
seconds (starts spread over the first S), the load of real people.

The server is what ``preflab serve`` runs, in its own process: ``preflab serve --role web --workers N
--server gunicorn|waitress`` (default gunicorn, 1 worker) on the temp SQLite file or ``--db URL`` (any
SQLAlchemy URL; ``--db pg`` starts a throwaway PostgreSQL, ``app.bench.pg``), with the annotators in
``--client-procs`` processes (``app.bench.load_client``): the multi-host setup of docs/deploy.md on one
machine. ``--server in-process`` runs waitress in this process instead (the first release's setup).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import threading
from contextlib import ExitStack, contextmanager
from datetime import datetime, timedelta, timezone
from pathlib import Path

from sqlalchemy import func, select
from sqlmodel import Session

from app import create_app
from app.bench.load_client import drive, processes
from app.config import Settings
from app.store import db
from app.store.engine import make_engine
from app.store.migrations import migrate
from app.store.models import Label, Pair, Run
from app.store.payload import encode_payload
from app.store.users import create_user


def _seed(engine, n_pairs: int, gold: bool = False) -> None:
    """``n_pairs`` ready pairs of one run. With ``gold``, every third pair is clearly one-sided (automatic
    gold) and the run qualifies on 5 gold pairs with a pass mark of 0 (these annotators answer blindly)."""
    import numpy as np

    arrays = {
        f"{s}_{k}": np.zeros(shape, np.float32)
        for s in ("left", "right")
        for k, shape in (
            ("obs", (50, 24)),
            ("actions", (50, 6)),
            ("true_rewards", (50,)),
            ("states", (50, 1)),
        )
    }
    blob, now = encode_payload(arrays), datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id="load", env="walker_walk", method="pebble", status="running", budget=n_pairs,
                  gold_first=5 if gold else 0, gold_pass=0, gold_rate=0.05))  # fmt: skip
        s.flush()
        for i in range(n_pairs):
            s.add(
                Pair(
                    id=f"load-{i:06d}",
                    run_id="load",
                    env="walker_walk",
                    segment_length=50,
                    payload=blob,
                    render_status="ready",
                    meta={"return_left": 10.0 if gold and i % 3 == 0 else 0.0, "return_right": 0.0},
                    left_clip="a.mp4",
                    right_clip="b.mp4",
                    created_at=now + timedelta(microseconds=i),
                )
            )
        s.commit()
    if engine.dialect.name == "postgresql":
        # The planner needs the new rows' statistics (without them the queue query sorts every ready
        # pair: 120 ms); autovacuum gathers them within a minute of a bulk insert, a benchmark cannot wait.
        with engine.connect() as conn:
            conn.exec_driver_sql("ANALYZE")
            conn.commit()


@contextmanager
def _in_process(app, threads: int):
    """``app`` under waitress in this process (the first release's setup: a temp SQLite file)."""
    from waitress import create_server

    srv = create_server(app, host="127.0.0.1", port=0, threads=threads)
    threading.Thread(target=srv.run, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{srv.effective_port}", os.getpid()
    finally:
        srv.close()


@contextmanager
def _served(inst: Path, url: str, workers: int, threads: int, server: str):
    """``preflab serve --role web --workers N --server S`` in its own process, on ``url``; yields its URL
    and pid (its web processes are its descendants)."""
    from app.bench.serve import ServeProcess

    proc = ServeProcess(inst, ["--role", "web", "--db", url, "--workers", str(workers), "--threads", str(threads),
                               "--server", server, "--media", str(inst / "media")]).start()  # fmt: skip
    try:
        yield proc.url.rstrip("/"), proc.proc.pid
    finally:
        proc.stop(timeout=60)


def run(annotators: int, seconds: float, out_dir: Path, pace: float = 0.0, gold: bool = False,
        db_url: str | None = None, workers: int = 1, client_procs: int = 1, threads: int = 8,
        keep_alive: bool = False, server: str = "in-process") -> dict:  # fmt: skip
    """Run the load check and return (and write) its summary (``pace`` > 0: one label per ``pace`` s each;
    ``gold``: with qualification and gold pairs, see ``_seed``; ``server`` gunicorn / waitress, or a
    ``db_url`` or ``workers`` > 1: ``preflab serve`` in its own process on that database, ``pg`` a throwaway
    PostgreSQL; in-process: waitress in this one)."""
    inst = Path(tempfile.mkdtemp(prefix="preflab-load-"))
    if server == "in-process" and (db_url is not None or workers > 1):
        server = "gunicorn"
    separate = server != "in-process"
    with ExitStack() as stack:
        if db_url == "pg":
            from app.bench.pg import temporary_postgres

            db_url = stack.enter_context(temporary_postgres())
        app = None
        if separate:
            db_url = db_url or f"sqlite:///{inst / 'preflab.sqlite'}"
            engine = make_engine(db_url)
            migrate(engine)
        else:
            app = create_app(Settings(instance_path=inst, secret_key="load"))
            engine = app.extensions["preflab.engine"]
        # a saturating run labels ~100-200 pairs/s: enough for any run, few for a seconds-long smoke run
        big = 200_000 if seconds > 30 and not pace and not separate else 50_000
        _seed(engine, big if seconds >= 10 else 5_000, gold)
        passwords = {f"a{i}": db.transact(engine, create_user, f"a{i}", "annotator") for i in range(annotators)}
        serving = _served(inst, db_url, workers, threads, server) if separate else _in_process(app, threads)
        with serving as (base, pid):
            watch = {"web": lambda: processes(parent=pid), "postgres": lambda: processes("postgres")}
            out = drive(base, passwords, seconds, pace, client_procs, watch, keep_alive)
        with Session(engine) as s:
            rows = s.exec(select(func.count()).select_from(Label)).scalar_one()
            doubled = s.exec(  # gold pairs are answered by everyone: only ordinary pairs can be doubled
                select(func.count()).select_from(
                    select(Label.pair_id).join(Pair, Pair.id == Label.pair_id).where(Pair.gold_answer.is_(None))
                    .group_by(Label.pair_id).having(func.count() > 1).subquery()
                )
            ).scalar_one()
            gold_answers = s.exec(
                select(func.count()).select_from(Label).join(Pair, Pair.id == Label.pair_id)
                .where(Pair.gold_answer.is_not(None))
            ).scalar_one()  # fmt: skip
        dialect = engine.dialect.name
        engine.dispose()

    def pct(xs, q):
        return round(statistics.quantiles(xs, n=100)[q - 1] * 1000, 2) if len(xs) > 1 else None

    summary = {
        "annotators": annotators,
        "seconds": seconds,
        "pace_s": pace,
        "database": dialect,
        "server": f"preflab serve --role web --workers {workers} --server {server}" if separate
        else "waitress in the benchmark process",  # fmt: skip
        "threads": threads,
        "web_processes": workers,
        "client_processes": client_procs,
        "client_connections": "one persistent per annotator" if keep_alive else "one per request",
        "labels_201": out["codes"].count(201),
        "labels_per_s": round(out["codes"].count(201) / seconds, 1),
        "label_rows": rows,
        "non_201": sorted(set(c for c in out["codes"] if c != 201)),
        "pairs_labeled_twice": doubled,
        "gold": gold,
        "gold_answers": gold_answers,
        "next_ms_p50": pct(out["next"], 50),
        "next_ms_p95": pct(out["next"], 95),
        "label_ms_p50": pct(out["label"], 50),
        "label_ms_p95": pct(out["label"], 95),
        "lost": out["codes"].count(201) - rows,
        # CPU seconds over the timed part: web processes, database server, simulated annotators, of
        # the machine's seconds x cores (what saturates first on one machine)
        "cpu_s": out["cpu_s"],
        "machine_cpu_s": round(seconds * (os.cpu_count() or 1), 1),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    name = (f"labels_paced_{pace:g}s" if pace else "labels_load") + ("_gold" if gold else "")
    name += "_keepalive" if keep_alive else ""
    if separate:
        name += f"_{dialect}_w{workers}" + ("_waitress" if server == "waitress" else "")
    (out_dir / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--annotators", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    ap.add_argument("--pace", type=float, default=0.0, help="seconds between one annotator's labels (0: saturate)")
    ap.add_argument("--gold", action="store_true", help="qualification and gold pairs on (see _seed)")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL, or 'pg' for a throwaway PostgreSQL (server in its "
                    "own process)")  # fmt: skip
    ap.add_argument("--workers", type=int, default=1, help="web processes (gunicorn for more than 1)")
    ap.add_argument("--client-procs", type=int, default=2, help="processes the simulated annotators run in")
    ap.add_argument("--threads", type=int, default=8, help="server threads per web process")
    ap.add_argument("--server", choices=("gunicorn", "waitress", "in-process"), default="gunicorn",
                    help="preflab serve's web server in its own process, or waitress in this one")  # fmt: skip
    ap.add_argument("--keep-alive", action="store_true", help="one persistent connection per annotator, as a "
                    "browser keeps (default: a new connection per request)")  # fmt: skip
    args = ap.parse_args()
    if args.pace < 0 or args.annotators < 1 or args.seconds <= 0 or args.workers < 1 or args.client_procs < 1:
        ap.error("--pace must be >= 0, --annotators, --workers, --client-procs >= 1, --seconds > 0")
    print(json.dumps(run(args.annotators, args.seconds, args.out, args.pace, args.gold, args.db, args.workers,
                         args.client_procs, args.threads, args.keep_alive, args.server), indent=2))  # fmt: skip
