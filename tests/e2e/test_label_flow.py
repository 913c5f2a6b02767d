"""End to end in a real headless Chromium: log in, watch both clips play in sync, label three pairs
with the keyboard, find three label rows in the SQLite file."""

from __future__ import annotations

import sqlite3
import threading
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Pair, Run
from app.store.payload import encode_payload
from app.store.queries import SWAP_CHOICE
from app.store.users import create_user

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


def walker_segments(n: int, length: int = 50) -> list[dict[str, np.ndarray]]:
    """Real walker_walk segments (random actions) with the physics states the renderer replays."""
    from learner.envs import make_env

    env = make_env("walker_walk", seed=0)
    rng = np.random.default_rng(0)
    segs = []
    obs = env.reset(seed=0)
    for _ in range(n):
        o, a, r, st = [], [], [], []
        for _ in range(length):
            action = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            st.append(env.physics_state())
            o.append(obs)
            step = env.step(action)
            a.append(action)
            r.append(step.reward)
            obs = step.obs
        segs.append({"obs": np.array(o), "actions": np.array(a), "true_rewards": np.array(r, np.float32),
                     "states": np.array(st)})
    env.close()
    return segs


@pytest.fixture
def server(tmp_path, request):
    """A waitress server with 4 rendered walker pairs; ``request.param`` (indirect): how many of them
    are copied as researcher-marked gold pairs, which then qualify a new annotator (default 0: none)."""
    from waitress import create_server

    from app.render.worker import run_worker
    from app.store.gold import make_gold

    n_gold = getattr(request, "param", 0)

    # A short undo window: qualification waits for it before judging the last gold answers (RELIABILITY 32).
    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e", undo_seconds=4)
    app = create_app(settings)
    media = app.config["PREFLAB"].media_dir
    engine = db.make_engine(settings.resolved().database_url)
    password = db.transact(engine, create_user, "ann", "annotator")
    segs = walker_segments(8)
    now = datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id="e2e", env="walker_walk", method="pebble", status="running", budget=10,
                  gold_first=n_gold, gold_pass=min(1, n_gold), gold_rate=0.0))  # fmt: skip
        s.flush()
        for i in range(4):
            arrays = {f"{side}_{k}": v for side, seg in (("left", segs[2 * i]), ("right", segs[2 * i + 1]))
                      for k, v in seg.items()}
            s.add(Pair(id=f"e2e-{i}", run_id="e2e", env="walker_walk", segment_length=50,
                       payload=encode_payload(arrays), render_status="pending", fps=FPS,
                       created_at=now + timedelta(seconds=i)))
        s.commit()
    # The real pipeline: the render worker replays the states and writes the clips the page plays.
    assert run_worker(str(engine.url), media, max_pairs=4) == 4
    assert len(list(media.glob("*.mp4"))) == 8
    with Session(engine) as s:
        for i in range(n_gold):
            make_gold(s, s.get(Pair, f"e2e-{i}"), "left", now, "researcher")
        s.commit()
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{srv.effective_port}", "password": password, "db": engine.url.database}
    srv.close()
    engine.dispose()
    app.extensions["preflab.engine"].dispose()


UNLOCKED = "() => !document.getElementById('labeler').classList.contains('unwatched')"

def log_in(page, server) -> None:
    """Log the annotator in through the form; the task box comes first."""
    page.goto(server["url"] + "/login")
    page.fill("input[name=username]", "ann")
    page.fill("input[name=password]", server["password"])
    page.click("button[type=submit]")
    page.wait_for_selector("#intro:not([hidden])")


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
        log_in(page, server)
        assert page.url == server["url"] + "/"
        # The task comes first: env and instruction, clips hidden, answer keys do nothing until Enter.
        assert "walker_walk" in page.inner_text("#intro-title")
        assert page.inner_text("#intro-text") == "The better clip walks forward faster while staying upright."
        assert page.is_hidden("#answers") and page.evaluate("document.activeElement.id") == "intro-start"
        page.screenshot(path=str(tmp_path / "task_1280.png"))
        page.set_viewport_size({"width": 375, "height": 740})
        page.screenshot(path=str(tmp_path / "task_375.png"))
        page.set_viewport_size({"width": 1280, "height": 800})
        page.keyboard.press("ArrowLeft")  # not an answer while the task is shown
        page.keyboard.press("Enter")
        page.wait_for_selector("#intro", state="hidden")
        assert page.inner_text("#task").startswith("walker_walk")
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
            page.wait_for_function(UNLOCKED, timeout=15_000)  # both clips played through once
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
        "SELECT l.pair_id, l.choice, l.response_ms, l.swapped FROM labels l JOIN annotators a"
        " ON a.id = l.annotator_id WHERE a.name = 'ann' ORDER BY l.id"
    ).fetchall()
    con.close()
    # The keys pressed, in the order shown; stored in the learner's order (sides may be shown swapped).
    assert all(r[3] in (0, 1) for r in rows)
    pressed = [SWAP_CHOICE[r[1]] if r[3] else r[1] for r in rows]
    assert [(r[0], p) for r, p in zip(rows, pressed, strict=True)] == list(zip(seen, ["left", "right", "equal"],
                                                                               strict=True))  # fmt: skip
    assert all(r[2] is not None and r[2] >= 0 for r in rows)
    # The export after a browser session: every human label says how it was shown, both ways occur here.
    import json

    from app.store.datasets import export_lines

    engine = db.make_engine(f"sqlite:///{server['db']}")
    with Session(engine) as s:
        lines = [json.loads(x) for x in export_lines(s, "e2e", "human")]
    engine.dispose()
    assert len(lines) == 3 and {x["swapped"] for x in lines} == {True, False}
    assert [x["label"] for x in sorted(lines, key=lambda x: seen.index(x["pair_id"]))] == [r[1] for r in rows]
    print("screenshots in", tmp_path)


def test_keys_wait_for_watching_and_focused_controls_keep_their_keys(server, tmp_path):
    """Answers unlock once both clips played through; ←/→ on the focused scrubber scrub; Enter after a
    mouse click does not answer the next pair; Space on a focused button presses it."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        posted: list[str] = []
        page.on("request", lambda r: posted.append(r.url) if r.method == "POST" and "/label" in r.url else None)
        log_in(page, server)
        page.keyboard.press("Enter")
        page.wait_for_function("() => document.querySelectorAll('#clips video').length === 2")
        first = page.get_attribute("#labeler", "data-pair-id")
        page.keyboard.press("ArrowLeft")  # too early: the clips have not played through
        page.wait_for_function("() => document.getElementById('status-text').textContent.startsWith('Watch both')")
        assert page.is_disabled("[data-choice=left]") and not posted
        page.screenshot(path=str(tmp_path / "locked_1280.png"))
        page.wait_for_function(UNLOCKED, timeout=15_000)
        page.focus("#scrub")
        page.keyboard.press("ArrowRight")  # scrubs, does not answer
        page.wait_for_timeout(400)
        assert not posted and page.get_attribute("#labeler", "data-pair-id") == first
        with page.expect_response(lambda r: r.url.endswith(f"/api/pairs/{first}/label")) as resp:
            page.click("[data-choice=equal]")  # the mouse
        assert resp.value.status == 201
        page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{first}'")
        second = page.get_attribute("#labeler", "data-pair-id")
        page.wait_for_function(UNLOCKED, timeout=15_000)
        page.keyboard.press("Enter")  # the clicked button must not have kept the focus
        page.wait_for_timeout(400)
        assert len(posted) == 1 and page.get_attribute("#labeler", "data-pair-id") == second
        page.focus("[data-choice=right]")
        with page.expect_response(lambda r: r.url.endswith(f"/api/pairs/{second}/label")) as resp:
            page.keyboard.press(" ")  # Space on a focused button presses it (not play/pause)
        assert resp.value.status == 201
        page.click("#history summary")  # my last answers, as they were shown to me
        page.wait_for_function("() => document.querySelectorAll('#history-list li').length === 2")
        items = page.inner_text("#history-list")
        assert "you chose Right" in items and "you chose Equal" in items and items.count("Change this answer") == 2
        captions = page.eval_on_selector_all("#history-list figcaption", "cs => cs.map(c => c.textContent)")
        assert captions == ["Left", "Right — your answer", "Left", "Right"]  # newest first; Equal marks neither
        assert page.eval_on_selector_all("#history-list figure.chosen", "fs => fs.length") == 1
        # thumbnails show a frame of the clip (not a black box): each has data at 0.1 s before being played
        page.wait_for_function("() => [...document.querySelectorAll('#history-list video')].every("
                               "v => v.readyState >= 2 && v.currentTime > 0.05 && v.paused)", timeout=10_000)
        page.click("#done")
        page.wait_for_selector("#summary:not([hidden])")
        assert page.inner_text("#summary-text").startswith("Today: 2 labels") and page.is_hidden("#answers")
        page.screenshot(path=str(tmp_path / "done_1280.png"), full_page=True)
        page.click("#resume")
        page.wait_for_selector("#summary", state="hidden")
        page.set_viewport_size({"width": 375, "height": 740})
        page.wait_for_timeout(300)
        page.screenshot(path=str(tmp_path / "phone_375.png"))
        # A phone compares: both clips side by side and every answer button on screen, without scrolling.
        rects = "es => es.map(e => e.getBoundingClientRect()).map(r => [r.left, r.top, r.right, r.bottom, r.width])"
        boxes = page.eval_on_selector_all("#clips video, #answers button", rects)
        clips, buttons = boxes[:2], boxes[2:]
        assert abs(clips[0][1] - clips[1][1]) < 1 and clips[0][2] <= clips[1][0]  # same row, left then right
        assert all(b[3] <= 740 and b[2] <= 375 for b in clips + buttons), boxes
        assert min(c[4] for c in clips) >= 150  # each clip still ≥ 150 px wide
        labels = page.eval_on_selector_all("#clips video", "vs => vs.map(v => v.getAttribute('aria-label'))")
        assert labels == ["Left clip", "Right clip"]
        browser.close()
    con = sqlite3.connect(server["db"])
    rows = con.execute("SELECT pair_id, choice, swapped, response_ms FROM labels ORDER BY id").fetchall()
    con.close()
    pressed = [(r[0], SWAP_CHOICE[r[1]] if r[2] else r[1]) for r in rows]
    assert pressed == [(first, "equal"), (second, "right")]
    assert all(r[3] is not None and r[3] >= 0 for r in rows)
    print("screenshots in", tmp_path)


@pytest.mark.parametrize("server", [2], indirect=True)
def test_gold_pairs_come_first_and_an_empty_queue_says_why(server, tmp_path):
    """A new annotator's first pairs are the run's gold pairs (their ids give nothing away); then the
    ordinary pairs they have not seen as gold (once the gold answers can no longer change); then the empty
    queue explains itself; "done for now" reports the day's labels and no gold numbers."""
    from playwright.sync_api import sync_playwright

    from app.store.queries import shown_swapped

    con = sqlite3.connect(server["db"])
    gold = dict(con.execute("SELECT id, gold_of FROM pairs WHERE gold_answer IS NOT NULL").fetchall())
    ann_id = con.execute("SELECT id FROM annotators WHERE name = 'ann'").fetchone()[0]
    con.close()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        log_in(page, server)
        page.keyboard.press("Enter")
        seen = []
        for _ in range(4):  # two gold pairs, then the two ordinary pairs I did not see as gold
            page.wait_for_function("() => document.querySelectorAll('#clips video').length === 2")
            pid = page.get_attribute("#labeler", "data-pair-id")
            seen.append(pid)
            page.wait_for_function(UNLOCKED, timeout=15_000)
            # The learner's left clip (every gold answer here is "left"), wherever it is shown to me.
            key = "ArrowRight" if shown_swapped("e2e", ann_id, pid) else "ArrowLeft"
            with page.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
                page.keyboard.press(key)
            assert resp.value.status == 201
            page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'"
                                   " || !document.getElementById('empty').hidden")
        page.wait_for_selector("#empty:not([hidden])", timeout=15_000)
        # On a slow machine the first look may still find the last answers inside their undo window ("being
        # checked"); the page looks again by itself, and what it settles on is what this test is about.
        page.wait_for_function("() => document.getElementById('labeler').dataset.emptyReason === 'starting'"
                               " && document.getElementById('empty-why').textContent.startsWith('The learner')",
                               timeout=30_000)  # fmt: skip
        why = page.inner_text("#empty-why")
        page.wait_for_function("() => document.getElementById('progress').textContent.startsWith('Today: 4')")
        progress = page.inner_text("#progress")
        reason = page.get_attribute("#labeler", "data-empty-reason")
        page.screenshot(path=str(tmp_path / "empty_why_1280.png"))
        page.set_viewport_size({"width": 375, "height": 740})
        page.screenshot(path=str(tmp_path / "empty_why_375.png"))
        page.set_viewport_size({"width": 1280, "height": 800})
        page.click("#done")
        page.wait_for_selector("#summary:not([hidden])")
        summary = page.inner_text("#summary-text")
        page.screenshot(path=str(tmp_path / "done_gold_1280.png"), full_page=True)
        browser.close()
    assert not errors, errors
    assert set(seen[:2]) == set(gold) and set(seen[2:]) == {"e2e-2", "e2e-3"}  # never e2e-0/1 again
    assert not any(x.startswith("gold") for x in seen)
    # No learner reports for this run yet: the page says so instead of polling silently.
    assert reason == "starting" and why == "The learner is starting; new pairs come shortly.", (reason, why)
    assert summary.startswith("Today: 4 labels") and "Check" not in summary, summary  # nothing points at gold
    assert progress == "Today: 4 labeled · 0 pairs left in the queue"  # not the originals of my gold pairs
    con = sqlite3.connect(server["db"])
    counted = con.execute("SELECT COUNT(*) FROM pairs WHERE labels_count = 1").fetchone()[0]
    con.close()
    assert counted == 2  # the ordinary pairs; gold answers count nowhere but in my gold accuracy
    print("screenshots in", tmp_path)


def test_watch_first_counts_only_what_was_on_screen(server):
    """Issue 29: clips playing behind the task box do not count; answers unlock only after both clips have
    played through on screen, measured from Start."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        labels: list[str] = []
        page.on("request", lambda r: labels.append(r.url) if r.url.endswith("/label") else None)
        log_in(page, server)
        page.wait_for_function("() => document.querySelectorAll('#preload video, #clips video').length >= 2")
        page.wait_for_timeout(4000)  # longer than a clip (50 steps at 30 fps): the box stays open meanwhile
        duration = page.evaluate("() => document.querySelector('#preload video, #clips video').duration")
        page.keyboard.press("Enter")
        started = page.evaluate("() => performance.now()")
        page.keyboard.press("ArrowLeft")  # at once: refused on the page, nothing sent
        page.wait_for_timeout(300)
        assert labels == [] and "Watch both clips" in page.inner_text("#status")
        assert "unwatched" in (page.get_attribute("#labeler", "class") or "")
        page.wait_for_function(UNLOCKED, timeout=15_000)
        unlocked = page.evaluate("() => performance.now()")
        browser.close()
    assert duration > 1.0 and (unlocked - started) / 1000 >= 0.9 * duration, (duration, unlocked - started)

