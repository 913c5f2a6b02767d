"""End to end in a real headless Chromium: after a realistic labeling session (keyboard and mouse, an undo, a
changed answer, skips) the four counts of one annotator agree — the page's progress line, "done for now",
the dashboard's "Labels" column and the JSONL export — with each other and with the label rows in SQLite;
and after the researcher excludes the annotator, the export keeps the lines (flagged), the dashboard count
stays, and the annotator's queue is empty."""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from datetime import datetime, timedelta, timezone

import pytest
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Pair, Run
from app.store.payload import encode_payload
from app.store.users import create_user
from tests.e2e.test_label_flow import CHROMIUM_ARGS, FPS, UNLOCKED, log_in, walker_segments

pytestmark = pytest.mark.slow

RUN = "counts"
N_PAIRS = 8
PROGRESS_RE = re.compile(r"^Today: (\d+) labeled · (\d+)(\+?) pairs? left in the queue$")
SUMMARY_RE = re.compile(r"^Today: (\d+) labels?\b")


@pytest.fixture
def lab(tmp_path):
    """A waitress server with ``N_PAIRS`` walker pairs rendered by the real render worker, on one running run
    with no gold pairs; an annotator ``ann`` and a researcher ``res``."""
    from waitress import create_server

    from app.render.worker import WorkerConfig, run_worker

    # An undo window wide enough for "Change this answer" on an answer two pairs back, on a slow machine.
    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e-counts", undo_seconds=60)
    app = create_app(settings)
    media = app.config["PREFLAB"].media_dir
    engine = db.make_engine(settings.resolved().database_url)
    ann_pw = db.transact(engine, create_user, "ann", "annotator")
    res_pw = db.transact(engine, create_user, "res", "researcher")
    segs = walker_segments(2 * N_PAIRS)
    now = datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id=RUN, env="walker_walk", method="pebble", status="running", budget=20,
                  gold_first=0, gold_pass=0, gold_rate=0.0))  # fmt: skip
        s.flush()
        for i in range(N_PAIRS):
            arrays = {f"{side}_{k}": v for side, seg in (("left", segs[2 * i]), ("right", segs[2 * i + 1]))
                      for k, v in seg.items()}
            s.add(Pair(id=f"{RUN}-{i}", run_id=RUN, env="walker_walk", segment_length=50,
                       payload=encode_payload(arrays), render_status="pending", fps=FPS,
                       created_at=now + timedelta(seconds=i)))
        s.commit()
    # Render every pair now (by default the worker keeps only 4 ready pairs ahead of the annotators).
    assert run_worker(str(engine.url), media, WorkerConfig(render_ahead=N_PAIRS), max_pairs=N_PAIRS) == N_PAIRS
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{srv.effective_port}", "password": ann_pw, "res_password": res_pw,
           "db": engine.url.database}  # fmt: skip
    srv.close()
    engine.dispose()
    app.extensions["preflab.engine"].dispose()


def sql_counts(path: str) -> tuple[int, int]:
    """(label rows of ann, ready ordinary pairs of the run), straight from the SQLite file."""
    con = sqlite3.connect(path)
    labels = con.execute("SELECT COUNT(*) FROM labels l JOIN annotators a ON a.id = l.annotator_id"
                         " WHERE a.name = 'ann'").fetchone()[0]  # fmt: skip
    ready = con.execute("SELECT COUNT(*) FROM pairs WHERE run_id = ? AND render_status = 'ready'"
                        " AND gold_answer IS NULL", (RUN,)).fetchone()[0]  # fmt: skip
    con.close()
    return labels, ready


def settled_text(page, selector: str, pattern: re.Pattern, want: str, timeout: float = 8.0) -> str:
    """The element's text once it matches ``pattern`` and stops changing (or equals ``want``); what it says
    after ``timeout`` otherwise, so a wrong count fails with the number the page showed."""
    end, last, stable_since = time.monotonic() + timeout, None, time.monotonic()
    while time.monotonic() < end:
        text = page.inner_text(selector).strip()
        if text == want:
            return text
        if text != last:
            last, stable_since = text, time.monotonic()
        elif pattern.match(text) and time.monotonic() - stable_since > 3.0:
            return text
        page.wait_for_timeout(150)
    return page.inner_text(selector).strip()


def pair_on_screen(page) -> str:
    return page.get_attribute("#labeler", "data-pair-id")


def test_four_counts_agree_after_a_session_and_after_exclusion(lab, tmp_path):
    from playwright.sync_api import sync_playwright

    t0 = time.monotonic()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        log_in(page, lab)
        page.keyboard.press("Enter")  # the task box
        page.wait_for_selector("#intro", state="hidden")

        answered: list[str] = []  # pair ids in the order of the answers that stand

        def answer(how: str, *, wait_watch: bool = True) -> str:
            """Answer the pair on screen with a key (``key:X``) or a click on an answer button (``click:X``)."""
            page.wait_for_function("() => document.querySelectorAll('#clips video').length === 2")
            pid = pair_on_screen(page)
            if wait_watch:
                page.wait_for_function(UNLOCKED, timeout=20_000)  # both clips played through once
            kind, what = how.split(":", 1)
            with page.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
                if kind == "key":
                    page.keyboard.press(what)
                else:
                    page.click(f"[data-choice={what}]")
            assert resp.value.status == 201, (how, resp.value.status)
            page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'",
                                   timeout=15_000)  # fmt: skip
            return pid

        # 1. An answer taken back at once with the Undo button (mouse), then answered again by mouse.
        a = answer("key:ArrowLeft")
        page.wait_for_selector("#undo:not([hidden])")
        with page.expect_response(lambda r: r.url.endswith(f"/api/pairs/{a}/undo")) as resp:
            page.click("#undo")
        assert resp.value.status == 200
        page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId === '{a}'")
        assert answer("click:right", wait_watch=False) == a  # seen before: no second watching
        answered.append(a)
        # 2.–4. keyboard: equal, skip; mouse: left
        answered.append(answer("key:ArrowUp"))
        c = answer("key:s")
        answered.append(c)
        answered.append(answer("click:left"))
        # 5. "Your last answers": change the skip (second newest) — it comes back on screen, answered anew.
        page.click("#history summary")
        page.wait_for_function("() => document.querySelectorAll('#history-list li').length === 4")
        items = page.locator("#history-list li")
        assert "you chose Can't tell" in items.nth(1).inner_text()
        with page.expect_response(lambda r: r.url.endswith(f"/api/pairs/{c}/undo")) as resp:
            items.nth(1).get_by_role("button", name="Change this answer").click()
        assert resp.value.status == 200
        page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId === '{c}'")
        assert answer("key:ArrowRight", wait_watch=False) == c
        answered.remove(c)
        answered.append(c)
        # 6.–7. one more skip by key, one equal by mouse
        answered.append(answer("key:ArrowDown"))
        answered.append(answer("click:equal"))
        page.wait_for_function("() => document.querySelectorAll('#history-list li').length === 6")
        assert len(set(answered)) == len(answered) == 6, answered

        n_sql, ready = sql_counts(lab["db"])

        # Count 1: the progress line (and the API behind it).
        progress = settled_text(page, "#progress", PROGRESS_RE,
                                f"Today: {n_sql} labeled · {ready - n_sql} pairs left in the queue")  # fmt: skip
        api_progress = page.request.get(lab["url"] + "/api/me/progress").json()
        # Count 2: "done for now".
        page.click("#done")
        page.wait_for_selector("#summary:not([hidden])")
        summary = page.inner_text("#summary-text")

        # Counts 3 and 4, as the researcher: the dashboard's table and its JSON, and the export.
        res = browser.new_page(viewport={"width": 1280, "height": 800})
        res.on("pageerror", lambda e: errors.append("dashboard: " + str(e)))
        res.goto(lab["url"] + "/login")
        res.fill("input[name=username]", "res")
        res.fill("input[name=password]", lab["res_password"])
        res.click("button[type=submit]")
        row = res.locator("#agreement tbody tr", has_text="ann")
        row.wait_for(timeout=15_000)
        dash_cell = row.locator("td").nth(1).inner_text()
        agreement = res.request.get(lab["url"] + f"/api/agreement?run={RUN}").json()
        api_labels = {r["annotator"]: r["labels"] for r in agreement["annotators"]}
        export = [json.loads(x) for x in res.request.get(lab["url"] + f"/export.jsonl?run={RUN}").text().splitlines()
                  if x.strip()]  # fmt: skip
        mine = [x for x in export if x["annotator"] == "ann"]

        seen = {"sqlite": n_sql, "progress": progress, "api_progress": api_progress, "summary": summary,
                "dashboard_cell": dash_cell, "api_labels": api_labels.get("ann"), "export": len(mine)}  # fmt: skip
        print("before exclusion:", seen)

        # Exclude with the dashboard's button (it asks first).
        res.once("dialog", lambda d: d.accept())
        with res.expect_response(lambda r: r.url.endswith("/api/annotators/ann/exclude")) as resp:
            row.get_by_role("button", name="Exclude").click()
        assert resp.value.status == 200
        excluded_result = resp.value.json()
        res.wait_for_function("() => document.getElementById('run-status').textContent.startsWith('ann excluded')")
        res.locator("#agreement tbody tr", has_text="excluded").wait_for(timeout=15_000)
        dash_cell_after = res.locator("#agreement tbody tr", has_text="ann").locator("td").nth(1).inner_text()
        agreement_after = res.request.get(lab["url"] + f"/api/agreement?run={RUN}").json()
        api_labels_after = {r["annotator"]: r["labels"] for r in agreement_after["annotators"]}.get("ann")
        export_after = [json.loads(x) for x in
                        res.request.get(lab["url"] + f"/export.jsonl?run={RUN}").text().splitlines() if x.strip()]
        mine_after = [x for x in export_after if x["annotator"] == "ann"]

        # The annotator's page, reloaded: nothing left, no new pair, and it says why.
        page.bring_to_front()
        nexts: list[int] = []
        page.on("response", lambda r: nexts.append(r.status) if "/api/pairs/next" in r.url else None)
        page.reload()
        page.wait_for_selector("#empty:not([hidden])", timeout=15_000)
        page.wait_for_function("() => document.getElementById('labeler').dataset.emptyReason", timeout=15_000)
        reason = page.get_attribute("#labeler", "data-empty-reason")
        progress_after = settled_text(page, "#progress", PROGRESS_RE,
                                      f"Today: {n_sql} labeled · 0 pairs left in the queue")  # fmt: skip
        api_progress_after = page.request.get(lab["url"] + "/api/me/progress").json()
        direct_next = page.request.get(lab["url"] + "/api/pairs/next").status
        clips_hidden = page.is_hidden("#clips") and page.is_hidden("#answers")
        shot = tmp_path / "counts_after_exclusion_1280.png"
        page.screenshot(path=str(shot))
        browser.close()
    n_sql_after, _ = sql_counts(lab["db"])
    print("after exclusion:", {"sqlite": n_sql_after, "progress": progress_after, "api_progress": api_progress_after,
                               "dashboard_cell": dash_cell_after, "api_labels": api_labels_after,
                               "export": len(mine_after), "excluded": excluded_result, "reason": reason,
                               "next_statuses": nexts + [direct_next]})  # fmt: skip
    print("screenshot:", shot)
    print(f"test body took {time.monotonic() - t0:.1f} s")

    assert not errors, errors
    # Before exclusion: six answers stand (the undone and the changed one once each), counted the same four ways.
    assert n_sql == 6 and ready == N_PAIRS, (n_sql, ready)
    m = PROGRESS_RE.match(progress)
    assert m, progress
    assert int(m.group(1)) == n_sql, seen
    assert api_progress["done_today"] == api_progress["done_total"] == n_sql, seen
    assert summary.startswith(f"Today: {n_sql} labels"), seen
    assert dash_cell.strip() == str(n_sql), seen
    assert api_labels.get("ann") == n_sql, seen
    assert len(mine) == n_sql, seen
    assert sorted(x["pair_id"] for x in mine) == sorted(answered)
    assert sum(x["label"] == "skip" for x in mine) == 1  # the changed skip is a preference now; one skip stays
    # What is left: the ready ordinary pairs less the ones I answered (my held pairs included).
    assert api_progress["queue_left"] == ready - n_sql == int(m.group(2)) and not m.group(3), seen
    # After exclusion: nothing removed, everything flagged, the same count on the dashboard; my queue is empty.
    assert excluded_result.get("excluded") is True, excluded_result
    assert n_sql_after == n_sql
    assert len(mine_after) == n_sql and all(x.get("excluded") is True for x in mine_after), mine_after
    assert dash_cell_after.strip() == str(n_sql) and api_labels_after == n_sql, (dash_cell_after, api_labels_after)
    assert progress_after == f"Today: {n_sql} labeled · 0 pairs left in the queue", progress_after
    assert api_progress_after["queue_left"] == 0 and api_progress_after["done_today"] == n_sql, api_progress_after
    assert reason == "excluded", reason
    assert nexts and all(s == 204 for s in nexts) and direct_next == 204, (nexts, direct_next)
    assert clips_hidden and shot.stat().st_size > 0
