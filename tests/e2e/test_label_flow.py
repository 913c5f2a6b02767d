"""End to end in a real headless Chromium: log in, watch both clips play in sync, label three pairs
with the keyboard, find three label rows in the SQLite file."""

from __future__ import annotations

import sqlite3
import threading
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from sqlmodel import Session

from app import create_app, db
from app.auth import create_user
from app.config import Settings
from app.models import Pair, Run
from app.payload import encode_payload

pytestmark = pytest.mark.slow

CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
FPS = 30


def make_clip(path, n_frames=90, size=128, shift=0, codec="libx264"):
    """A small moving-square clip: H.264 yuv420p + faststart MP4, or VP9 WebM."""
    import imageio_ffmpeg

    extra = ["-movflags", "+faststart", "-preset", "ultrafast"] if codec == "libx264" else ["-b:v", "200k"]
    w = imageio_ffmpeg.write_frames(
        str(path),
        (size, size),
        fps=FPS,
        codec=codec,
        pix_fmt_out="yuv420p",
        macro_block_size=16,
        output_params=extra,
    )
    w.send(None)
    for t in range(n_frames):
        f = np.full((size, size, 3), 40, np.uint8)
        f[..., 1] = np.linspace(40, 140, size, dtype=np.uint8)[None, :]
        x = (3 * t + shift) % (size - 24)
        f[50:74, x : x + 24] = (250, 200, 40)
        w.send(np.ascontiguousarray(f))
    w.close()


@pytest.fixture
def server(tmp_path):
    from waitress import create_server

    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e")
    app = create_app(settings)
    media = app.config["PREFLAB"].media_dir
    for i, side in enumerate(("left", "right")):
        make_clip(media / f"{side}.mp4", shift=i * 30)
        make_clip(media / f"{side}.webm", shift=i * 30, codec="libvpx-vp9")
    engine = db.make_engine(settings.resolved().database_url)
    password = db.transact(engine, create_user, "ann", "annotator")
    rng = np.random.default_rng(0)
    now = datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id="e2e", env="walker_walk", method="pebble", status="running", budget=10))
        s.flush()
        for i in range(4):
            arrays = {
                f"{sd}_{k}": rng.standard_normal(shape).astype(np.float32)
                for sd in ("left", "right")
                for k, shape in (
                    ("obs", (50, 24)),
                    ("actions", (50, 6)),
                    ("true_rewards", (50,)),
                    ("states", (50, 18)),
                )
            }
            s.add(
                Pair(
                    id=f"e2e-{i}",
                    run_id="e2e",
                    env="walker_walk",
                    segment_length=50,
                    payload=encode_payload(arrays),
                    render_status="ready",
                    fps=FPS,
                    created_at=now + timedelta(seconds=i),
                    left_clip="left.mp4",
                    right_clip="right.mp4",
                    left_clip_webm="left.webm",
                    right_clip_webm="right.webm",
                )
            )
        s.commit()
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{srv.effective_port}", "password": password, "db": engine.url.database}
    srv.close()
    engine.dispose()
    app.extensions["preflab.engine"].dispose()


SYNC_JS = """() => {
  const [a, b] = document.querySelectorAll('#clips video');
  return {ready: [a.readyState, b.readyState], t: [a.currentTime, b.currentTime],
          paused: [a.paused, b.paused],
          src: a.currentSrc};
}"""


def test_label_three_pairs_with_keyboard(server, tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server["url"] + "/login")
        page.fill("input[name=username]", "ann")
        page.fill("input[name=password]", server["password"])
        page.click("button[type=submit]")
        page.wait_for_url(server["url"] + "/")
        page.wait_for_function(
            "() => { const v = document.querySelectorAll('#clips video');"
            " return v.length === 2 && [...v].every(x => x.readyState >= 2 && x.currentTime > 0); }",
            timeout=15_000,
        )
        first = page.evaluate(SYNC_JS)
        page.wait_for_timeout(800)
        later = page.evaluate(SYNC_JS)
        print("playing", later["src"])
        assert min(first["ready"]) >= 2 and not any(later["paused"])
        assert later["t"][0] > first["t"][0], (first, later)  # time advances
        assert abs(later["t"][0] - later["t"][1]) <= 1.0 / FPS + 1e-3, later  # in sync, ±1 frame
        page.wait_for_function("() => document.getElementById('progress').textContent.startsWith('Today')")
        page.screenshot(path=str(tmp_path / "label_page.png"))
        page.set_viewport_size({"width": 768, "height": 1024})  # tablet
        page.screenshot(path=str(tmp_path / "label_page_tablet.png"))
        page.set_viewport_size({"width": 1280, "height": 800})

        seen = []
        for i, key in enumerate(("ArrowLeft", "ArrowRight", "ArrowUp")):
            pid = page.get_attribute("#labeler", "data-pair-id")
            seen.append(pid)
            with page.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
                page.keyboard.press(key)
            assert resp.value.status == 201
            page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'")
            if i == 0:  # take the first answer back with U, then answer that pair again
                with page.expect_response(
                    lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/undo")
                ) as resp:
                    page.keyboard.press("u")
                assert resp.value.status == 200
                page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId === '{pid}'")
                with page.expect_response(
                    lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")
                ) as resp:
                    page.keyboard.press(key)
                assert resp.value.status == 201
                page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'")
        page.wait_for_function("() => document.getElementById('progress').textContent.startsWith('Today: 3')")
        page.screenshot(path=str(tmp_path / "after_three.png"))
        browser.close()
    assert len(set(seen)) == 3
    assert not errors, errors
    con = sqlite3.connect(server["db"])
    rows = con.execute(
        "SELECT l.pair_id, l.choice, l.response_ms FROM labels l JOIN annotators a ON a.id = l.annotator_id"
        " WHERE a.name = 'ann' ORDER BY l.id"
    ).fetchall()
    con.close()
    assert [(r[0], r[1]) for r in rows] == list(zip(seen, ["left", "right", "equal"], strict=True))
    assert all(r[2] is not None and r[2] >= 0 for r in rows)
    print("screenshots in", tmp_path)
