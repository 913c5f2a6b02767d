"""Issue 27 end to end in a real Chromium: `pairs make` and `campaign new --k 2` on a fresh database, a real
render worker, two annotators label every pair in the browser, and the dashboard's campaign panel counts it."""

from __future__ import annotations

import threading

import pytest
from click.testing import CliRunner

from app import create_app
from app.cli import cli
from app.config import Settings
from app.render.worker import run_worker
from app.store import db
from app.store.users import create_user
from tests.e2e.test_label_flow import CHROMIUM_ARGS, UNLOCKED

pytestmark = pytest.mark.slow
PAIRS = 2
SHOT = "docs/screenshots/campaign_panel_1280.png"


def _label_all(browser, url: str, name: str, password: str, key: str) -> int:
    """Log ``name`` in, start, and answer with ``key`` until the queue is empty; returns how many answered."""
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(url + "/login")
    page.fill("input[name=username]", name)
    page.fill("input[name=password]", password)
    page.click("button[type=submit]")
    page.wait_for_selector("#intro:not([hidden])")
    page.keyboard.press("Enter")
    page.wait_for_selector("#intro", state="hidden")
    answered = 0
    for _ in range(PAIRS):
        page.wait_for_function("() => document.getElementById('labeler').dataset.pairId", timeout=15_000)
        pid = page.get_attribute("#labeler", "data-pair-id")
        page.wait_for_function(UNLOCKED, timeout=15_000)  # both clips played through once
        with page.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
            page.keyboard.press(key)
        assert resp.value.status == 201
        answered += 1
        if answered < PAIRS:
            page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'")
    page.close()
    return answered


def test_two_annotators_label_a_campaign_and_the_panel_counts_it(tmp_path):
    from playwright.sync_api import sync_playwright
    from waitress import create_server

    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e", undo_seconds=4)
    app = create_app(settings)
    url_db = settings.resolved().database_url
    path = tmp_path / "walker.jsonl.gz"
    r = CliRunner().invoke(cli, ["pairs", "make", "--env", "walker_walk", "--source", "random", "--pairs", str(PAIRS),
                                 "--segment-length", "20", "--out", str(path), "--no-progress"])  # fmt: skip
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["campaign", "new", "--env", "walker_walk", "--pairs", str(path), "--k", "2",
                                 "--gold", "0", "--gold-rate", "0", "--run", "camp", "--db", url_db,
                                 "--no-progress"])  # no gold pairs: each annotator meets exactly the 2 pairs
    assert r.exit_code == 0 and r.stdout.strip().splitlines()[-1] == "camp", r.output
    more, bad = tmp_path / "more.jsonl.gz", tmp_path / "bad.jsonl"
    r = CliRunner().invoke(cli, ["pairs", "make", "--env", "walker_walk", "--pairs", "2", "--seed", "1",
                                 "--segment-length", "20", "--out", str(more), "--no-progress"])  # fmt: skip
    assert r.exit_code == 0, r.output
    bad.write_text('{"schema": "preflab.pair/1"}\n')
    assert run_worker(url_db, app.config["PREFLAB"].media_dir, max_pairs=PAIRS) == PAIRS  # the real renderer
    engine = db.make_engine(url_db)
    words = {n: db.transact(engine, create_user, n, role) for n, role in
             (("ann", "annotator"), ("bob", "annotator"), ("res", "researcher"))}  # fmt: skip
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    threading.Thread(target=srv.run, daemon=True).start()
    url = f"http://127.0.0.1:{srv.effective_port}"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            assert _label_all(browser, url, "ann", words["ann"], "ArrowLeft") == PAIRS
            assert _label_all(browser, url, "bob", words["bob"], "ArrowRight") == PAIRS
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url + "/login")
            page.fill("input[name=username]", "res")
            page.fill("input[name=password]", words["res"])
            page.click("button[type=submit]")
            page.wait_for_url(lambda u: "/account/password" in u or "/research" in u or u.endswith("/"))
            page.goto(url + "/research")
            page.wait_for_selector("#campaign-panel:not([hidden])")
            page.wait_for_function("() => document.getElementById('campaign-stats').children.length === 8")
            stats = page.inner_text("#campaign-stats")
            people = page.inner_text("#campaign-annotators")
            page.locator("#campaign-panel").scroll_into_view_if_needed()
            page.screenshot(path=SHOT)
            # The dashboard's upload: a bad file is refused with its line, a good one becomes a campaign
            page.set_input_files("#campaign-upload input[name=file]", str(bad))
            page.fill("#campaign-upload input[name=k]", "1")
            page.click("#campaign-upload button[type=submit]")
            page.wait_for_function("() => document.getElementById('campaign-upload-status').textContent"
                                   ".includes(': line ')")  # not "Checking every line…"
            refused = page.inner_text("#campaign-upload-status")
            page.set_input_files("#campaign-upload input[name=file]", str(more))
            page.click("#campaign-upload button[type=submit]")
            page.wait_for_function("() => document.getElementById('campaign-upload-status').textContent"
                                   ".startsWith('Campaign ')")  # fmt: skip
            made = page.inner_text("#campaign-upload-status")
            browser.close()
    finally:
        srv.close()
        engine.dispose()
        app.extensions["preflab.engine"].dispose()
    flat = " ".join(stats.split())
    assert f"Pairs {PAIRS}" in flat and f"With k = 2 labels {PAIRS}" in flat and "Left 0" in flat, flat
    assert "ETA done" in flat, flat
    assert "ann" in people and "bob" in people, people
    assert refused.startswith("bad.jsonl: line 1: ") and "\n" not in refused, refused
    assert made.startswith("Campaign ") and "2 pairs added (0 there already) from 2 lines" in made, made
