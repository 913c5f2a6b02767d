"""Does an annotator wait for video? A scripted annotator against real render workers and a real queue.

A session's queries arrive as one batch of pending pairs in a fresh SQLite database (as the learner
posts them); ``workers`` real ``app.render.worker`` processes render ahead (K = ``render_ahead``);
the annotator claims the next ready pair with the app's own ``claim_next``, watches it for
``interval_s`` and labels it with ``submit_label``. The wait for each pair is the time from asking
until a ready pair was there. The first pair's wait is the cold start of a batch (one pair's render
time); "never waits" is about every pair after it.
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
from sqlmodel import Session

from app.config import utcnow
from app.store.engine import make_engine, transact
from app.store.migrations import migrate
from app.store.models import Annotator, Pair, Run
from app.store.payload import encode_payload
from app.store.queries import claim_next, submit_label

ROOT = Path(__file__).resolve().parents[2]
WAITED_S = 0.1  # a claim this late means the annotator saw a spinner (polling every 20 ms)


def _filler(t: int) -> dict[str, np.ndarray]:
    """The payload contract's non-state arrays as zeros: rendering reads only the states."""
    arrays = {f"{side}_{k}": np.zeros((t, 1), np.float32) for side in ("left", "right") for k in ("obs", "actions")}
    return {**arrays, "left_true_rewards": np.zeros(t, np.float32), "right_true_rewards": np.zeros(t, np.float32)}


def _add_pairs(session: Session, env_name: str, segments: list[np.ndarray], tag: str) -> list[str]:
    ids, now = [], utcnow()
    for i in range(0, len(segments) - 1, 2):
        pid = f"{tag}{i // 2:03d}"
        left, right = segments[i], segments[i + 1]
        blob = encode_payload({**_filler(len(left)), "left_states": left, "right_states": right})
        session.add(
            Pair(
                id=pid, run_id="bench", env=env_name, segment_length=len(left), payload=blob,
                created_at=now + timedelta(microseconds=i),
            )
        )
        ids.append(pid)
    return ids


def _retire(session: Session, ids: list[str]) -> None:
    for pid in ids:
        session.get(Pair, pid).labels_count = 1


def _all_ready(engine, ids: list[str]) -> bool:
    with Session(engine) as s:
        return all(s.get(Pair, i).render_status == "ready" for i in ids)


def _claim(engine, annotator_id: int) -> str | None:
    def claim(session: Session) -> str | None:
        pair = claim_next(session, annotator_id, utcnow(), lease_s=60)
        return None if pair is None else pair.id

    return transact(engine, claim)


def annotate_session(
    env_name: str,
    segments: list[np.ndarray],
    out_dir: Path,
    workers: int = 1,
    render_ahead: int = 4,
    interval_s: float = 2.0,
) -> dict:
    """Label ``len(segments) // 2`` pairs every ``interval_s`` while ``workers`` render; the waits."""
    shutil.rmtree(out_dir / "media", ignore_errors=True)  # cached clips would make the waits look free
    out_dir.mkdir(parents=True, exist_ok=True)
    db = out_dir / "prefetch.sqlite"
    db.unlink(missing_ok=True)
    url = f"sqlite:///{db}"
    engine = make_engine(url)
    migrate(engine)
    with Session(engine) as s:
        s.add(Run(id="bench", env=env_name, method="pebble", status="running"))
        s.add(ann := Annotator(name="bench"))
        s.commit()
        annotator_id = ann.id
    # Warm-up pairs, one per worker, so that GL contexts and imports are not in the waits.
    warm = transact(engine, _add_pairs, env_name, segments[: 2 * workers], "warm")
    args = ["--db", url, "--media", str(out_dir / "media"), "--ahead", str(render_ahead), "--poll", "0.05"]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "app.render.worker", *args], cwd=ROOT, stdout=subprocess.DEVNULL
        )
        for _ in range(workers)
    ]
    try:
        deadline = time.monotonic() + 300
        while not _all_ready(engine, warm):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError("render workers did not come up")
            time.sleep(0.1)
        transact(engine, _retire, warm)  # out of the queue, as if labeled
        ids = transact(engine, _add_pairs, env_name, segments[2 * workers :], "pair")
        waits = []
        for _ in ids:
            t_ask = time.monotonic()
            while (pair_id := _claim(engine, annotator_id)) is None:
                time.sleep(0.02)
            waits.append(time.monotonic() - t_ask)
            time.sleep(interval_s)  # watching both clips, deciding
            transact(engine, lambda s, pid=pair_id: submit_label(s, pid, annotator_id, "left", utcnow()))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=60)
        engine.dispose()
    later = waits[1:]
    return {
        "workers": workers,
        "render_ahead": render_ahead,
        "interval_s": interval_s,
        "pairs": len(ids),
        "first_pair_wait_s": round(waits[0], 3),
        "later_wait_max_s": round(max(later), 3),
        "later_wait_median_s": round(statistics.median(later), 3),
        "later_waits_over_0.1s": sum(w > WAITED_S for w in later),
        "never_waits_after_first": all(w <= WAITED_S for w in later),
    }
