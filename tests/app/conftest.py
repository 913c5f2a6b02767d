"""Fixtures for the web app: an app on a real temp SQLite file, a settable clock, accounts, pairs, clips."""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db, queries
from app.store.models import Label, Pair, Run
from app.store.payload import encode_payload
from app.store.users import create_user

OBS, ACT, H = 24, 6, 8  # walker_walk sizes, short segments


class FakeClock:
    """A clock tests move by hand (aware UTC)."""

    def __init__(self, start: datetime = datetime(2026, 12, 12, 10, 0, 0, tzinfo=timezone.utc)):
        self.now = start

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


def make_clip(path: Path, n_frames: int = 30, fps: int = 30, size: int = 64, shift: int = 0) -> None:
    """A small H.264 (yuv420p, faststart) MP4 of a square moving across a gradient."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        str(path),
        (size, size),
        fps=fps,
        codec="libx264",
        pix_fmt_out="yuv420p",
        macro_block_size=16,
        output_params=["-movflags", "+faststart", "-preset", "ultrafast"],
    )
    writer.send(None)
    yy, xx = np.mgrid[0:size, 0:size]
    for t in range(n_frames):
        frame = np.zeros((size, size, 3), np.uint8)
        frame[..., 0] = (xx * 255 // size).astype(np.uint8)
        frame[..., 2] = (yy * 255 // size).astype(np.uint8)
        x = (t * 2 + shift) % (size - 12)
        frame[20:32, x : x + 12] = 255
        writer.send(np.ascontiguousarray(frame))
    writer.close()


@pytest.fixture(scope="session")
def clip_files(tmp_path_factory) -> list[Path]:
    """Two clips made once per test session."""
    folder = tmp_path_factory.mktemp("clips")
    paths = [folder / "a.mp4", folder / "b.mp4"]
    for i, p in enumerate(paths):
        make_clip(p, shift=i * 10)
    return paths


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def settings(tmp_path, clock) -> Settings:
    return Settings(instance_path=tmp_path / "instance", secret_key="test-secret", clock=clock)


@pytest.fixture
def app(settings):
    application = create_app(settings)
    application.config["TESTING"] = True
    yield application
    engine_of(application).dispose()


def engine_of(app):
    return app.extensions["preflab.engine"]


@dataclass
class Account:
    name: str
    password: str
    role: str


@pytest.fixture
def make_user(app):
    def make(name: str, role: str = "annotator") -> Account:
        return Account(name, db.transact(engine_of(app), create_user, name, role), role)

    return make


def csrf_of(client) -> str:
    with client.session_transaction() as sess:
        return sess.get("csrf", "")


def login(client, account: Account):
    """Log ``client`` in through the form; returns the response of the POST."""
    client.get("/login")
    return client.post(
        "/login", data={"username": account.name, "password": account.password, "csrf_token": csrf_of(client)}
    )


@pytest.fixture
def client_as(app, make_user):
    """``client_as("annotator", name="ann")``: a test client logged in, with ``.csrf`` and ``.account``."""

    def make(role: str = "annotator", name: str | None = None):
        account = make_user(name or f"{role}{len(made)}", role)
        c = app.test_client()
        assert login(c, account).status_code == 302
        c.csrf = csrf_of(c)
        c.account = account
        made.append(c)
        return c

    made: list = []
    return make


def pair_arrays(rng: np.random.Generator, h: int = H) -> dict[str, np.ndarray]:
    arrays = {}
    for side in ("left", "right"):
        arrays[f"{side}_obs"] = rng.standard_normal((h, OBS)).astype(np.float32)
        arrays[f"{side}_actions"] = rng.uniform(-1, 1, (h, ACT)).astype(np.float32)
        arrays[f"{side}_true_rewards"] = rng.uniform(0, 1, h).astype(np.float32)
        arrays[f"{side}_states"] = rng.standard_normal((h, 18))
    return arrays


@pytest.fixture
def add_pairs(app, clock, clip_files):
    """``add_pairs(n, k=1, run_id="run1")``: n ready pairs whose clips are in the media folder."""
    media = app.config["PREFLAB"].media_dir
    for p in clip_files:
        shutil.copy(p, media / p.name)
    counter = {"n": 0}

    def add(n: int, k: int = 1, run_id: str = "run1", ready: bool = True, seed: int = 0,
            gold_first: int = 0) -> list[str]:  # fmt: skip
        """Pairs of ``run_id`` (made with ``gold_first`` qualification pairs; 0: none, as most tests want)."""
        rng = np.random.default_rng(seed + counter["n"])
        ids = []
        with Session(engine_of(app)) as s:
            if s.get(Run, run_id) is None:
                s.add(
                    Run(
                        id=run_id,
                        env="walker_walk",
                        method="pebble",
                        teacher="human",
                        status="running",
                        budget=100,
                        gold_first=gold_first,
                        gold_pass=min(4, gold_first),
                    )
                )
                s.flush()
            for _ in range(n):
                counter["n"] += 1
                pid = f"{run_id}-p{counter['n']:04d}"
                created = clock.now + timedelta(microseconds=counter["n"])
                s.add(pair_row(pid, run_id, rng, created, k, ready, tags=[], meta={"query": "uniform"}, fps=30))
                ids.append(pid)
            s.commit()
        return ids

    return add


@pytest.fixture
def rows(app):
    """``rows(Model, *where)``: how many rows of a table (default ``Label``) match."""

    def count(model=Label, *where) -> int:
        with Session(engine_of(app)) as s:
            return s.exec(select(func.count()).select_from(model).where(*where)).scalar_one()

    return count


def send_json(client, url: str, body=None, csrf: bool = True, method: str = "post"):
    """A JSON request with the client's CSRF header (or without it)."""
    headers = {"X-CSRFToken": client.csrf} if csrf else {}
    return getattr(client, method)(url, json=body if body is not None else {}, headers=headers)


@pytest.fixture
def send():
    return send_json


@pytest.fixture
def engine(app):
    return engine_of(app)


def shown_choice(secret: str, annotator_id: int, pair_id: str, learner_choice: str) -> str:
    """The button a person presses on the page to answer ``learner_choice`` in the learner's order (the
    page may show the pair's sides swapped to them)."""
    swapped = queries.shown_swapped(secret, annotator_id, pair_id)
    return queries.SWAP_CHOICE[learner_choice] if swapped else learner_choice


def account_id(app, name: str) -> int:
    from app.store.models import Annotator

    with Session(engine_of(app)) as s:
        return s.exec(select(Annotator.id).where(Annotator.name == name)).scalar_one()


@pytest.fixture
def auth_helpers():
    """``(login, csrf_of)`` for tests that drive the login form themselves."""
    return login, csrf_of


def pair_row(
    pid: str, run_id: str, rng, created_at: datetime, k: int = 1, ready: bool = True, **extra
) -> Pair:
    """A walker Pair row with a random payload; ready ones point at clips a.mp4 / b.mp4."""
    return Pair(
        id=pid,
        run_id=run_id,
        env="walker_walk",
        segment_length=H,
        payload=encode_payload(pair_arrays(rng)),
        render_status="ready" if ready else "pending",
        labels_wanted=k,
        created_at=created_at,
        left_clip="a.mp4" if ready else None,
        right_clip="b.mp4" if ready else None,
        **extra,
    )


def insert_pairs(
    engine, n: int, start: datetime, k: int = 1, run_id: str = "run1", seed: int = 0
) -> list[str]:
    """n ready pairs (clips a.mp4 / b.mp4) in any database."""
    rng = np.random.default_rng(seed)
    with Session(engine) as s:
        if s.get(Run, run_id) is None:
            s.add(Run(id=run_id, env="walker_walk", method="pebble", status="running", budget=100))
            s.flush()
        ids = [f"{run_id}-q{i:04d}" for i in range(n)]
        for i, pid in enumerate(ids):
            s.add(pair_row(pid, run_id, rng, start + timedelta(microseconds=i), k))
        s.commit()
    return ids


@pytest.fixture
def pair_inserter():
    return insert_pairs


def claim_all(engine, uids, now) -> dict[int, str | None]:
    """Every annotator in ``uids`` claims its next pair at once (threads behind a barrier)."""
    barrier = threading.Barrier(len(uids))
    got: dict[int, str | None] = {}

    def worker(uid):
        barrier.wait()
        pair = db.transact(engine, queries.claim_next, uid, now, 300)
        got[uid] = pair.id if pair else None

    threads = [threading.Thread(target=worker, args=(u,)) for u in uids]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return got
