"""app/render_worker.py: exclusive claims, expiring leases, render-ahead, and a SIGKILLed worker's pair
taken over by the next worker once its lease runs out."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from sqlmodel import Session

from app.config import utcnow
from app.render.worker import WorkerConfig, claim_pair, fail_exhausted, finish_pair, next_claim, run_worker
from app.store.engine import make_engine, transact
from app.store.migrations import migrate
from app.store.models import Annotator, Pair, Run
from app.store.payload import encode_payload

ROOT = Path(__file__).resolve().parents[3]
NOW = datetime(2026, 12, 12, 10, 0, 0, tzinfo=timezone.utc)


@pytest.fixture
def db(tmp_path):
    url = f"sqlite:///{tmp_path / 'preflab.sqlite'}"
    engine = make_engine(url)
    migrate(engine)
    with Session(engine) as s:
        s.add(Run(id="run1", env="walker_walk", method="pebble", status="running"))
        s.commit()
    yield url, engine
    engine.dispose()


def walker_payload(seed: int, length: int) -> bytes:
    """A real walker pair: two random-action segments with their physics states."""
    from learner.envs import make_env

    env = make_env("walker_walk", seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    arrays = {}
    for side in ("left", "right"):
        steps, states = [], []
        for _ in range(length):
            a = rng.uniform(-1, 1, env.act_dim)
            steps.append((env.step(a), a))
            states.append(env.physics_state())
        arrays[f"{side}_obs"] = np.array([s.obs for s, _ in steps])
        arrays[f"{side}_actions"] = np.array([a for _, a in steps], dtype=np.float32)
        arrays[f"{side}_true_rewards"] = np.array([s.reward for s, _ in steps], dtype=np.float32)
        arrays[f"{side}_states"] = np.array(states)
    return encode_payload(arrays)


def add_pairs(engine, n: int, payload: bytes = b"", length: int = 50, **fields) -> list[str]:
    ids = [f"p{i:03d}" for i in range(n)]
    with Session(engine) as s:
        for i, pid in enumerate(ids):
            s.add(
                Pair(
                    id=pid,
                    run_id="run1",
                    env="walker_walk",
                    segment_length=length,
                    payload=payload,
                    created_at=NOW + timedelta(seconds=i),
                    **fields,
                )
            )
        s.commit()
    return ids


def get(engine, pair_id: str) -> Pair:
    with Session(engine) as s:
        return s.get(Pair, pair_id)


def test_racing_claims_get_distinct_pairs(db):
    _, engine = db
    add_pairs(engine, 6)
    barrier, won = threading.Barrier(8), []

    def claim(i: int) -> None:
        barrier.wait()
        won.append(transact(engine, claim_pair, f"w{i}", NOW, 60.0))

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    got = [w for w in won if w is not None]
    assert sorted(got) == [f"p{i:03d}" for i in range(6)] and won.count(None) == 2
    assert {get(engine, pid).render_status for pid in got} == {"rendering"}


def test_live_lease_is_kept_and_expired_one_retaken(db):
    _, engine = db
    add_pairs(engine, 1)
    assert transact(engine, claim_pair, "a", NOW, 30.0) == "p000"
    assert transact(engine, claim_pair, "b", NOW + timedelta(seconds=29), 30.0) is None
    assert transact(engine, claim_pair, "b", NOW + timedelta(seconds=31), 30.0) == "p000"
    pair = get(engine, "p000")
    assert (pair.render_worker, pair.render_attempts) == ("b", 2)
    assert pair.render_lease_until == NOW + timedelta(seconds=61)


def test_last_attempt_dying_marks_failed(db):
    _, engine = db
    add_pairs(engine, 1, render_status="rendering", render_attempts=3, render_lease_until=NOW)
    assert transact(engine, claim_pair, "a", NOW + timedelta(seconds=1), 30.0, 3) is None
    assert transact(engine, fail_exhausted, NOW + timedelta(seconds=1), 3) == 1
    assert get(engine, "p000").render_status == "failed"


def test_render_ahead_waits_while_enough_pairs_are_ready(db):
    _, engine = db
    add_pairs(engine, 2, render_status="ready")
    with Session(engine) as s:
        s.add(
            Pair(
                id="todo",
                run_id="run1",
                env="walker_walk",
                segment_length=50,
                payload=b"",
                created_at=NOW + timedelta(seconds=9),
            )
        )
        s.add(Annotator(id=1, name="ann"))
        s.commit()
    cfg = WorkerConfig(render_ahead=2, worker_id="w")
    assert transact(engine, next_claim, cfg, NOW) is None  # two ready pairs nobody holds: K met
    with Session(engine) as s:  # an annotator now views one of them: one short of K
        s.get(Pair, "p000").reserved_by, s.get(Pair, "p000").reserved_until = 1, NOW + timedelta(minutes=5)
        s.commit()
    assert transact(engine, next_claim, cfg, NOW) == "todo"


def test_a_stopped_runs_pairs_neither_fill_the_budget_nor_go_first(db):
    """Issue 29: stop a run with ready pairs, start another: its pairs are rendered at once."""
    _, engine = db
    add_pairs(engine, 3, render_status="ready")  # run1's, ready, nobody holds them
    add_pairs_of = [("old-pending", "run1", 0), ("new-1", "run2", 20), ("new-2", "run2", 21)]
    with Session(engine) as s:
        s.add(Run(id="run2", env="walker_walk", method="pebble", status="running"))
        s.flush()
        for pid, run, t in add_pairs_of:
            s.add(Pair(id=pid, run_id=run, env="walker_walk", segment_length=50, payload=b"",
                       created_at=NOW + timedelta(seconds=t)))  # fmt: skip
        s.commit()
    cfg = WorkerConfig(render_ahead=2, worker_id="w")
    assert transact(engine, next_claim, cfg, NOW) is None  # run1 running: its 3 ready pairs meet K
    with Session(engine) as s:
        s.get(Run, "run1").status = "stopped"
        s.commit()
    assert transact(engine, next_claim, cfg, NOW) == "new-1"  # not run1's older pending pair
    assert transact(engine, next_claim, cfg, NOW) == "new-2"
    assert transact(engine, next_claim, cfg, NOW) is None  # nothing of the stopped run is rendered


def test_research_pairs_come_after_peoples_and_do_not_wait_for_the_budget(db):
    """Pairs nobody labels (pseudo-label samples, oracle pairs a researcher opened) render last, whatever the
    render-ahead budget, and also for a run that has ended."""
    _, engine = db
    with Session(engine) as s:
        s.add(Run(id="done", env="walker_walk", method="strapper", status="finished"))
        s.flush()
        for pid, run, t, wanted in [("research-old", "run1", 0, 0), ("person-1", "run1", 5, 1),
                                    ("research-done", "done", 1, 0), ("person-done", "done", 2, 1),
                                    ("person-2", "run1", 9, 1)]:  # fmt: skip
            s.add(Pair(id=pid, run_id=run, env="walker_walk", segment_length=50, payload=b"", labels_wanted=wanted,
                       created_at=NOW + timedelta(seconds=t)))  # fmt: skip
        s.commit()
    cfg = WorkerConfig(render_ahead=1, worker_id="w")
    assert transact(engine, next_claim, cfg, NOW) == "person-1"  # the older research pair waits
    with Session(engine) as s:
        s.get(Pair, "person-1").render_status = "ready"  # K met: one ready pair nobody holds
        s.commit()
    assert transact(engine, next_claim, cfg, NOW) == "research-old"  # not person-2: the budget is full
    assert transact(engine, next_claim, cfg, NOW) == "research-done"  # a finished run's research pair
    assert transact(engine, next_claim, cfg, NOW) is None  # person-2 waits for the budget, person-done for ever
    with Session(engine) as s:
        s.get(Pair, "person-1").labels_count = 1  # answered: below K again
        s.commit()
    assert transact(engine, next_claim, cfg, NOW) == "person-2"
    assert transact(engine, next_claim, cfg, NOW) is None


def test_a_campaign_being_imported_gets_its_first_k_pairs_rendered_and_no_live_run_waits_for_it(db):
    """Issue 27: a hidden, importing campaign's first K pairs are rendered (ready when it opens); they do not
    fill the budget of the running runs, and the rest of the import is not rendered ahead of a live pair."""
    _, engine = db
    with Session(engine) as s:
        s.add(Run(id="camp", env="walker_walk", method="campaign", campaign=True,
                  importing_until=NOW + timedelta(minutes=10)))  # fmt: skip
        s.flush()
        for i in range(4):
            s.add(Pair(id=f"c{i}", run_id="camp", env="walker_walk", segment_length=50, payload=b"",
                       created_at=NOW + timedelta(seconds=i)))  # fmt: skip
        s.add(Pair(id="live", run_id="run1", env="walker_walk", segment_length=50, payload=b"",
                   created_at=NOW + timedelta(seconds=9)))  # fmt: skip
        s.commit()
    cfg = WorkerConfig(render_ahead=2, worker_id="w")
    for want in ("c0", "c1"):
        assert transact(engine, next_claim, cfg, NOW) == want
        assert transact(engine, finish_pair, want, "w", {"left_clip": "a.mp4", "right_clip": "b.mp4"}, 30)
    assert transact(engine, next_claim, cfg, NOW) == "live"  # the campaign has its K; run1 has none ready
    with Session(engine) as s:
        s.get(Run, "camp").importing_until = None  # the import ended: an ordinary (created) run now
        s.commit()
    assert transact(engine, next_claim, cfg, NOW) is None


def test_bad_payload_fails_after_max_attempts(db, tmp_path):
    url, engine = db
    add_pairs(engine, 1, payload=b"not an npz")
    stop = threading.Event()
    cfg = WorkerConfig(poll_s=0.05, max_attempts=2, worker_id="w")
    worker = threading.Thread(target=run_worker, args=(url, tmp_path / "media", cfg), kwargs={"stop": stop})
    worker.start()
    deadline = time.monotonic() + 30
    while get(engine, "p000").render_status != "failed" and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    worker.join(10)
    pair = get(engine, "p000")
    assert (pair.render_status, pair.render_attempts) == ("failed", 2)
    assert "Error" in pair.render_error and pair.left_clip is None


def start_worker(url: str, media: Path, lease_s: float) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "app.render.worker",
        "--db",
        url,
        "--media",
        str(media),
        "--lease",
        str(lease_s),
        "--poll",
        "0.1",
    ]
    return subprocess.Popen(
        cmd,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(engine, pair_id: str, status: str, timeout: float) -> Pair:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pair = get(engine, pair_id)
        if pair.render_status == status:
            return pair
        time.sleep(0.01)
    raise AssertionError(f"{pair_id} never became {status}: {get(engine, pair_id).render_status}")


@pytest.mark.slow
def test_sigkilled_workers_pair_is_rendered_by_the_next(db, tmp_path):
    url, engine = db
    length, lease = 120, 2.0  # 240 frames: seconds of rendering, a wide window to kill in
    add_pairs(engine, 1, payload=walker_payload(0, length), length=length)
    media = tmp_path / "media"
    first = start_worker(url, media, lease)
    try:
        wait_for(engine, "p000", "rendering", timeout=60)
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=10)
    assert first.returncode == -signal.SIGKILL
    held = get(engine, "p000")
    assert (held.render_status, held.render_attempts) == ("rendering", 1)
    assert held.render_worker.endswith(f":{first.pid}")

    second = start_worker(url, media, lease)
    try:
        while utcnow() < held.render_lease_until:  # the live lease is respected while the second polls
            assert get(engine, "p000").render_worker == held.render_worker
            time.sleep(0.05)
        done = wait_for(engine, "p000", "ready", timeout=90)
    finally:
        second.send_signal(signal.SIGTERM)
        out, err = second.communicate(timeout=30)
    assert second.returncode == 0, err
    assert "rendered 1 pairs" in out
    assert done.render_worker.endswith(f":{second.pid}") and done.render_attempts == 2
    assert done.fps == 30 and done.left_clip != done.right_clip
    import cv2

    for name in (done.left_clip, done.right_clip):
        cap = cv2.VideoCapture(str(media / name))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == length
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (320, 240)
        cap.release()


def metaworld_pair(seed: int, length: int) -> tuple[bytes, np.ndarray, dict]:
    """A button-press pair whose env was made with ``seed``: (payload, left states, that env's scene)."""
    from learner.envs import make_env

    env = make_env("button-press", seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    arrays = {}
    for side in ("left", "right"):
        obs, acts, states = [], [], []
        for _ in range(length):
            acts.append(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
            obs.append(env.step(acts[-1]).obs)
            states.append(env.physics_state())
        arrays.update({f"{side}_obs": np.array(obs), f"{side}_actions": np.array(acts),
                       f"{side}_true_rewards": np.zeros(length, np.float32),
                       f"{side}_states": np.array(states)})  # fmt: skip
    scene = env.scene()
    env.close()
    return encode_payload(arrays), arrays["left_states"], scene


@pytest.mark.slow
def test_metaworld_pairs_render_in_their_scene_or_their_runs_seed(db, tmp_path):
    """A pair with a stored scene is drawn in it; one without, in the scene of its run's seed (not seed 0's)."""
    import cv2

    from app.render.pipeline import ClipRenderer
    from tests.app.render.test_pipeline import COUNTER_ROWS, box_x

    url, engine = db
    stored, stored_states, stored_scene = metaworld_pair(6, 4)
    legacy, legacy_states, seed_scene = metaworld_pair(5, 4)
    with Session(engine) as s:
        s.add(Run(id="mw", env="button-press", method="pebble", status="running", config_json='{"seed": 5}'))
        s.commit()  # before its pairs: the unit of work does not order inserts by foreign key
        for pid, blob, scene in (("stored", stored, {"left": stored_scene, "right": stored_scene}),
                                 ("legacy", legacy, None)):  # fmt: skip
            s.add(Pair(id=pid, run_id="mw", env="button-press", segment_length=4, payload=blob, scene=scene,
                       created_at=NOW))  # fmt: skip
        s.commit()
    media = tmp_path / "media"
    assert run_worker(url, media, WorkerConfig(poll_s=0.05, worker_id="w"), max_pairs=2) == 2
    with ClipRenderer() as r:
        for pid, states, scene in (("stored", stored_states, stored_scene), ("legacy", legacy_states, seed_scene)):
            pair = get(engine, pid)
            assert pair.render_status == "ready"
            cap = cv2.VideoCapture(str(media / pair.left_clip))
            ok, bgr = cap.read()
            cap.release()
            assert ok
            clip = bgr[COUNTER_ROWS:, :, ::-1]
            truth = r.frames("button-press", states[:1], scene)[0, COUNTER_ROWS:]
            seed0 = r.frames("button-press", states[:1])[0, COUNTER_ROWS:]
            assert abs(box_x(truth) - box_x(seed0)) > 5  # the two scenes put the box apart
            assert abs(box_x(clip) - box_x(truth)) < 2, pid  # the clip shows it where the states' env had it
