"""Render farm (a benchmark, issue 13): K ``preflab serve --role render`` processes that share nothing
but the database URL, each in its own temp folder, on a throwaway PostgreSQL.

``python -m app.bench.render_farm --env button-press --pairs 40 --procs 1,2,4 --out DIR`` seeds
each K's own database with the same pending pairs, starts K render processes (one render worker
each), and times the pairs becoming ready: pairs/s between the first and the last (the steady rate;
each process pays its MuJoCo / GL start before its first clip) and from the start. ``--kill``
(default on) then SIGKILLs one of two processes while it holds a pair's lease: the pair must be
rendered again by the other once the lease runs out, and every ready pair must have both clips in
the database, each a whole video (all its frames decode). Writes ``DIR/render_farm.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time
from pathlib import Path

from sqlalchemy import func, select, text
from sqlmodel import Session

from app.bench.pg import temporary_postgres
from app.bench.prefetch import _add_pairs
from app.bench.render import make_segments
from app.store.engine import make_engine
from app.store.migrations import migrate
from app.store.models import Clip, Pair, Run


def _database(server: str, name: str) -> str:
    admin = make_engine(server).execution_options(isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f"CREATE DATABASE {name}"))
    admin.dispose()
    return server.rsplit("/", 1)[0] + "/" + name


def _seed(url: str, env: str, segments: list) -> tuple:
    engine = make_engine(url)
    migrate(engine)
    with Session(engine) as s:
        s.add(Run(id="bench", env=env, method="pebble", status="running", budget=len(segments)))
        s.flush()
        ids = _add_pairs(s, env, segments, "farm-")
        s.commit()
    return engine, ids


def _start(url: str):
    """One render host: its own working folder and media folder, nothing shared but ``url``; no
    render-ahead cap (no annotators here: the cap would stop the farm after a few pairs)."""
    from app.bench.serve import ServeProcess

    home = Path(tempfile.mkdtemp(prefix="preflab-render-host-"))
    return ServeProcess(home, ["--role", "render", "--db", url, "--render-workers", "1", "--render-ahead", "100000",
                               "--media", str(home / "media")]).start()  # fmt: skip


def _stop(hosts: list) -> None:
    for h in hosts:
        if h.proc.poll() is None:
            h.stop(timeout=60)


def _ready_count(engine) -> int:
    with Session(engine) as s:
        return s.exec(select(func.count()).select_from(Pair).where(Pair.render_status == "ready")).scalar_one()


def _wait_ready(engine, n: int, timeout_s: float) -> list[float]:
    """Poll until ``n`` pairs are ready; the monotonic time each one was first seen ready."""
    seen: list[float] = []
    end = time.monotonic() + timeout_s
    while len(seen) < n:
        if time.monotonic() > end:
            raise RuntimeError(f"only {len(seen)} of {n} pairs ready after {timeout_s:.0f} s")
        got = _ready_count(engine)
        seen += [time.monotonic()] * (got - len(seen))
        time.sleep(0.1)
    return seen


def measure(server: str, env: str, segments: list, k: int) -> dict:
    """Pairs/s of ``k`` render processes on a database of their own."""
    engine, ids = _seed(_database(server, f"farm{k}"), env, segments)
    t0 = time.monotonic()
    procs = [_start(engine.url.render_as_string(hide_password=False)) for _ in range(k)]
    try:
        times = _wait_ready(engine, len(ids), 1800)
    finally:
        _stop(procs)
    with Session(engine) as s:
        workers = s.exec(select(Pair.render_worker, func.count()).group_by(Pair.render_worker)).all()
    engine.dispose()
    steady = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None
    return {"processes": k, "pairs": len(ids), "wall_s": round(times[-1] - t0, 1),
            "first_ready_s": round(times[0] - t0, 1), "pairs_per_s_steady": round(steady, 3) if steady else None,
            "pairs_per_s_from_start": round(len(ids) / (times[-1] - t0), 3),
            "pairs_by_worker": sorted(c for _, c in workers)}  # fmt: skip


def _frames(blob: bytes, suffix: str) -> int:
    import cv2

    with tempfile.NamedTemporaryFile(suffix=suffix) as f:
        f.write(blob)
        f.flush()
        cap = cv2.VideoCapture(f.name)
        n = 0
        while cap.read()[0]:
            n += 1
        cap.release()
    return n


def kill_mid_clip(server: str, env: str, segments: list, lease_s: float = 60.0) -> dict:
    """Two render processes; SIGKILL the one holding a lease mid-clip; check what the other does
    (``lease_s``: the render workers' lease, ``app.render.worker.WorkerConfig``)."""
    engine, ids = _seed(_database(server, "farmkill"), env, segments)
    url = engine.url.render_as_string(hide_password=False)
    procs = [_start(url) for _ in range(2)]
    victim = orphan = None
    try:
        end = time.monotonic() + 600
        while victim is None and time.monotonic() < end:  # a lease held by a worker of process 0
            with Session(engine) as s:
                held = s.exec(select(Pair.id, Pair.render_worker).where(Pair.render_status == "rendering")).all()
            tree = _tree(procs[0].proc.pid)
            for pid, worker in held:
                if worker and int(worker.rsplit(":", 1)[1]) in tree:
                    victim, orphan, victim_pids = procs[0], pid, tree
                    break
            time.sleep(0.05)
        if victim is None:
            raise RuntimeError("process 0 never held a lease")
        # The whole host at once (its render worker has its own process group and, told by SIGTERM,
        # would finish the clip first): SIGKILL every process of it, the worker mid-clip.
        for pid in sorted(victim_pids, reverse=True):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        killed_at = time.monotonic()
        _wait_ready(engine, len(ids), 600 + lease_s)
        recovered_s = time.monotonic() - killed_at
    finally:
        _stop(procs)
    with Session(engine) as s:
        pair = s.get(Pair, orphan)
        ready = s.exec(select(Pair).where(Pair.render_status == "ready")).scalars().all()
        names = [n for p in ready for n in (p.left_clip, p.right_clip, p.left_clip_webm, p.right_clip_webm) if n]
        clips = dict(s.exec(select(Clip.name, Clip.data).where(Clip.name.in_(names))).all())
        frames = {n: _frames(clips[n], Path(n).suffix) for n in names if n in clips}
        result = {
            "lease_s": lease_s, "pairs": len(ids), "ready": len(ready), "recovered_s": round(recovered_s, 1),
            "orphan_attempts": pair.render_attempts,
            "orphan_rendered_by_other": int(pair.render_worker.rsplit(":", 1)[1]) not in victim_pids,
            "clips_expected": len(names), "clips_in_db": len(clips),
            "clip_rows_total": s.exec(select(func.count()).select_from(Clip)).scalar_one(),  # no stray half clip
            "clips_whole": sum(1 for n in names if frames.get(n) == pair.segment_length),
            "frames_seen": sorted(set(frames.values())),
        }  # fmt: skip
    engine.dispose()
    return result


def _tree(root: int) -> set[int]:
    from app.bench.load_client import processes

    return processes(parent=root)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="button-press")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--procs", default="1,2,4", help="render processes to time, comma-separated")
    ap.add_argument("--no-kill", action="store_true", help="skip the kill-mid-clip check")
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    args = ap.parse_args()
    ks = [int(k) for k in args.procs.split(",") if k.strip()]
    if args.pairs < 2 or (ks and min(ks) < 1) or (not ks and args.no_kill):
        ap.error("--pairs >= 2 and --procs of positive integers (empty: the kill check alone)")
    segments = make_segments(args.env, 2 * args.pairs)
    out: dict = {"env": args.env, "cores": os.cpu_count(), "runs": []}
    with temporary_postgres() as server:
        for k in ks:
            out["runs"].append(measure(server, args.env, segments, k))
            print(json.dumps(out["runs"][-1]), flush=True)
        if not args.no_kill:
            out["kill"] = kill_mid_clip(server, args.env, segments[: 2 * min(args.pairs, 12)])
            print(json.dumps(out["kill"]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "render_farm.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
