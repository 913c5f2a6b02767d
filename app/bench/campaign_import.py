"""A large campaign import, timed (a benchmark): ``python -m app.bench.campaign_import --pairs 10000``.

Makes a walker_walk pairs file of ``--pairs`` lines (``--pool`` real random-policy pairs of 50 steps from
``learner.pair_make``, repeated under fresh pair ids: every state loads into the simulator), starts one
render worker on a fresh SQLite file, then runs ``preflab campaign new`` in a subprocess under
``/usr/bin/time -v``. Reports its wall time and peak RSS, when the campaign's run appeared (the check pass
over), when its first pair was rendered and when the import ended, and the longest wait of a write
transaction probed every 0.25 s meanwhile (what an annotator's label would have waited for the lock).
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from sqlalchemy import select, text
from sqlmodel import Session

from app.store.engine import make_engine, transact
from app.store.migrations import migrate
from app.store.models import Pair, Run

ROOT = Path(__file__).resolve().parents[2]
_CLI = "import sys; from app.cli import main; sys.argv[0] = 'preflab'; main()"


def write_file(path: Path, pairs: int, pool: int, seed: int = 0) -> int:
    """``pairs`` lines cycling through ``pool`` made pairs, ids ``bench-<i>``; returns the file's bytes."""
    from learner.pair_files import encode_pair
    from learner.pair_make import MakeConfig, make_pairs

    halves = []
    for rec in make_pairs(MakeConfig(env="walker_walk", source="random", pairs=pool, seed=seed)):
        head, tail = encode_pair(dataclasses.replace(rec, pair_id="@ID@")).split('"@ID@"')
        halves.append((head, tail))
    with gzip.open(path, "wt", compresslevel=1) as f:  # as `pairs make` writes them
        for i in range(pairs):
            head, tail = halves[i % pool]
            f.write(f'{head}"bench-{i:07d}"{tail}')
    return path.stat().st_size


class Watch(threading.Thread):
    """Polls the database: when the run appears, its first pair is ready, the import ends; probes a write."""

    def __init__(self, url: str, period_s: float = 0.25):
        super().__init__(daemon=True)
        self.engine, self.period_s, self.t0 = make_engine(url, busy_ms=600_000), period_s, time.perf_counter()
        self.seen: dict[str, float] = {}
        self.waits: list[float] = []
        self.ready_at_end = 0
        self.done = threading.Event()

    def _mark(self, key: str) -> None:
        self.seen.setdefault(key, round(time.perf_counter() - self.t0, 1))

    def run(self) -> None:
        while not self.done.is_set():
            t = time.perf_counter()
            transact(self.engine, lambda s: s.exec(text("UPDATE runs SET updated_at = updated_at WHERE id = ''")))
            self.waits.append(time.perf_counter() - t)  # BEGIN IMMEDIATE: waits for any writer's lock
            with Session(self.engine) as s:
                run = s.exec(select(Run)).scalars().first()
                if run is not None:
                    self._mark("run_appeared_s")
                    ready = s.exec(select(Pair.id).where(Pair.run_id == run.id, Pair.render_status == "ready")).first()
                    if ready is not None:
                        self._mark("first_ready_s")
                    if getattr(run, "importing_until", None) is None and run.status == "running":  # or older code
                        self._mark("import_ended_s")
                        self.ready_at_end = len(s.exec(select(Pair.id).where(Pair.render_status == "ready")).all())
                        return
            time.sleep(self.period_s)


def _time_v(stderr: str, key: str) -> str:
    m = re.search(rf"{re.escape(key)}: (.+)", stderr)
    return m.group(1).strip() if m else "?"


def measure(pairs: int, pool: int, folder: Path, render: bool = True) -> dict:
    """Make the file, import it beside a render worker; the numbers as a dict."""
    path, db, media = folder / f"walker_{pairs}.jsonl.gz", folder / "bench.sqlite", folder / "media"
    t = time.perf_counter()
    size = write_file(path, pairs, pool)
    made_s = time.perf_counter() - t
    for stale in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
        stale.unlink(missing_ok=True)  # a fresh database each time, also in a reused --dir
    url = f"sqlite:///{db}"
    migrate(make_engine(url))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    worker = None
    if render:
        worker = subprocess.Popen([sys.executable, "-m", "app.render.worker", "--db", url, "--media", str(media),
                                   "--poll", "0.2"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                  stderr=(folder / "worker.log").open("w"))  # fmt: skip
        time.sleep(5)  # its GL context and imports, before the import starts
    watch = Watch(url)
    watch.start()
    try:
        t = time.perf_counter()
        out = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", _CLI, "campaign", "new", "--env",
                              "walker_walk", "--pairs", str(path), "--db", url, "--k", "2", "--gold", "0",
                              "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True)  # fmt: skip
        wall = time.perf_counter() - t
        watch.join(timeout=60)
    finally:
        watch.done.set()
        if worker is not None:
            worker.terminate()
            worker.wait(timeout=60)
    if out.returncode != 0:
        raise SystemExit(f"campaign new failed: {out.stderr[-2000:]}")
    peak_kb = int(_time_v(out.stderr, "Maximum resident set size (kbytes)"))
    return {"pairs": pairs, "pool": pool, "file_mb": round(size / 1e6, 1), "make_file_s": round(made_s, 1),
            "wall_s": round(wall, 1), "peak_rss_mb": round(peak_kb / 1024, 1),
            "cpu_user_s": _time_v(out.stderr, "User time (seconds)"), "db_mb": round(db.stat().st_size / 1e6, 1),
            **watch.seen, "ready_when_it_opened": watch.ready_at_end, "render_worker": render,
            "max_write_wait_s": round(max(watch.waits), 3), "write_probes": len(watch.waits),
            "cli": out.stdout.strip().splitlines()[-2]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=10_000)
    ap.add_argument("--pool", type=int, default=500, help="Distinct made pairs the file cycles through.")
    ap.add_argument("--no-render", action="store_true", help="No render worker beside the import.")
    ap.add_argument("--dir", type=Path, help="Folder for the file and database (default: a temp folder).")
    args = ap.parse_args()
    if args.dir is not None:
        args.dir.mkdir(parents=True, exist_ok=True)
        print(json.dumps(measure(args.pairs, args.pool, args.dir, not args.no_render), indent=2))
        return
    with tempfile.TemporaryDirectory(prefix="preflab-campaign-") as tmp:
        print(json.dumps(measure(args.pairs, args.pool, Path(tmp), not args.no_render), indent=2))


if __name__ == "__main__":
    main()
