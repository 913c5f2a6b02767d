"""Issue 27 end to end in a real Chromium: `pairs make` and `campaign new --k 2` for walker_walk and button-press
on a fresh database, a real render worker, two annotators label every pair in the browser, the dashboard's
campaign panel counts it, and both exports (JSONL, Preference Transformer's arrays) hold what they answered."""

from __future__ import annotations

import gzip
import json
import threading

import numpy as np
import pytest
from click.testing import CliRunner
from sqlmodel import Session, select

from app import create_app
from app.cli import cli
from app.config import Settings
from app.render.worker import run_worker
from app.store import db
from app.store.models import Annotator
from app.store.queries import shown_swapped
from app.store.users import create_user
from tests.e2e.test_label_flow import CHROMIUM_ARGS, UNLOCKED

pytestmark = pytest.mark.slow
PAIRS = 2  # per env
ENVS = {"press": "button-press", "camp": "walker_walk"}  # campaign -> env; the newer (camp) opens the panel
SECRET = "e2e"  # the app's secret: it keys which sides each annotator sees swapped
SHOT = "docs/screenshots/campaign_panel_1280.png"


def _label_all(browser, url: str, name: str, password: str, annotator_id: int, choose) -> dict[str, str]:
    """Log ``name`` in, start, and answer every pair (``choose(i)``: the learner's side to prefer for the i-th,
    pressed wherever it is shown) until the queue is empty; returns pair id -> that choice."""
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(url + "/login")
    page.fill("input[name=username]", name)
    page.fill("input[name=password]", password)
    page.click("button[type=submit]")
    page.wait_for_selector("#intro:not([hidden])")
    page.keyboard.press("Enter")
    page.wait_for_selector("#intro", state="hidden")
    answered: dict[str, str] = {}
    briefs = 0
    for i in range(PAIRS * len(ENVS)):
        page.wait_for_function("() => document.getElementById('labeler').dataset.pairId", timeout=15_000)
        pid = page.get_attribute("#labeler", "data-pair-id")
        page.wait_for_function(UNLOCKED, timeout=15_000)  # both clips played through once
        want = choose(i)
        on_left = (want == "left") != shown_swapped(SECRET, annotator_id, pid)
        with page.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
            page.keyboard.press("ArrowLeft" if on_left else "ArrowRight")
        assert resp.value.status == 201
        answered[pid] = want
        if i < PAIRS * len(ENVS) - 1:
            page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'"
                                   " || !document.getElementById('intro').hidden")
            if page.is_visible("#intro"):  # the next pair is the other env's: its task is briefed first
                briefs += 1
                page.keyboard.press("Enter")
                page.wait_for_selector("#intro", state="hidden")
    page.close()
    assert briefs >= 1, name  # both envs' pairs came, the second behind its own task
    return answered


def test_two_annotators_label_two_envs_campaigns_the_panel_counts_and_both_exports_hold_it(tmp_path):
    from playwright.sync_api import sync_playwright
    from waitress import create_server

    settings = Settings(instance_path=tmp_path / "instance", secret_key=SECRET, undo_seconds=4)
    app = create_app(settings)
    url_db = settings.resolved().database_url
    files = {}
    for run_id, env in ENVS.items():  # press first: camp, the newer, is the campaign the panel opens on
        files[run_id] = path = tmp_path / f"{env}.jsonl.gz"
        r = CliRunner().invoke(cli, ["pairs", "make", "--env", env, "--source", "random", "--pairs", str(PAIRS),
                                     "--segment-length", "20", "--out", str(path), "--no-progress"])  # fmt: skip
        assert r.exit_code == 0, r.output
        r = CliRunner().invoke(cli, ["campaign", "new", "--env", env, "--pairs", str(path), "--k", "2", "--gold",
                                     "0", "--gold-rate", "0", "--run", run_id, "--db", url_db,
                                     "--no-progress"])  # no gold pairs: each annotator meets exactly these pairs
        assert r.exit_code == 0 and r.stdout.strip().splitlines()[-1] == run_id, r.output
    more, bad = tmp_path / "more.jsonl.gz", tmp_path / "bad.jsonl"
    r = CliRunner().invoke(cli, ["pairs", "make", "--env", "walker_walk", "--pairs", "2", "--seed", "1",
                                 "--segment-length", "20", "--out", str(more), "--no-progress"])  # fmt: skip
    assert r.exit_code == 0, r.output
    bad.write_text('{"schema": "preflab.pair/1"}\n')
    n_pairs = PAIRS * len(ENVS)
    assert run_worker(url_db, app.config["PREFLAB"].media_dir, max_pairs=n_pairs) == n_pairs  # the real renderer
    engine = db.make_engine(url_db)
    words = {n: db.transact(engine, create_user, n, role) for n, role in
             (("ann", "annotator"), ("bob", "annotator"), ("res", "researcher"))}  # fmt: skip
    with Session(engine) as s:
        ids = {a.name: a.id for a in s.exec(select(Annotator))}
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    threading.Thread(target=srv.run, daemon=True).start()
    url = f"http://127.0.0.1:{srv.effective_port}"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            # ann always prefers the learner's left; bob alternates, so some pairs agree and some tie
            gave = {"ann": _label_all(browser, url, "ann", words["ann"], ids["ann"], lambda i: "left"),
                    "bob": _label_all(browser, url, "bob", words["bob"], ids["bob"],
                                      lambda i: ("left", "right")[i % 2])}  # fmt: skip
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
    _check_exports(tmp_path, url_db, files, gave)


def _majority(choices: list[str]) -> list[float]:
    """Preference Transformer's label of a pair: [1, 0] first segment preferred, [0, 1] second, [0.5, 0.5] a tie."""
    left, right = choices.count("left"), choices.count("right")
    return [1.0, 0.0] if left > right else [0.0, 1.0] if right > left else [0.5, 0.5]


def _check_exports(tmp_path, url_db: str, files: dict, gave: dict[str, dict[str, str]]) -> None:
    """Both export formats hold every answer the annotators gave: each label in the JSONL, the majority per pair
    (and the segments of the pairs file) in the Preference Transformer arrays of each campaign."""
    jsonl = tmp_path / "labels.jsonl"
    r = CliRunner().invoke(cli, ["export", "--db", url_db, "--out", str(jsonl)])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in jsonl.read_text().splitlines()]
    assert {(x["annotator"], x["pair_id"]): x["label"] for x in lines} == \
        {(who, pid): c for who, answers in gave.items() for pid, c in answers.items()}  # fmt: skip
    assert len(lines) == 2 * PAIRS * len(ENVS) and all(x["env"] == ENVS[x["run_id"]] for x in lines)
    rows_seen = []
    for run_id, env in ENVS.items():
        with gzip.open(files[run_id], "rt") as f:
            made = sorted((json.loads(line) for line in f), key=lambda o: o["pair_id"])  # PT's rows: by pair id
        out = tmp_path / f"{run_id}.npz"
        r = CliRunner().invoke(cli, ["export", "--db", url_db, "--out", str(out), "--format", "preference-transformer",
                                     "--run", run_id])  # fmt: skip
        assert r.exit_code == 0 and f"wrote {PAIRS} pairs (preference-transformer)" in r.stdout, r.output
        with np.load(out, allow_pickle=False) as npz:
            pt = dict(npz)
        want = [_majority([gave["ann"][o["pair_id"]], gave["bob"][o["pair_id"]]]) for o in made]
        assert pt["labels"].tolist() == want, (env, pt["labels"], want)
        for i, o in enumerate(made):
            assert np.array_equal(pt["observations"][i], np.asarray(o["left"]["observations"], np.float32)), env
            assert np.array_equal(pt["actions_2"][i], np.asarray(o["right"]["actions"], np.float32)), env
        rows_seen += want
    assert [1.0, 0.0] in rows_seen and [0.5, 0.5] in rows_seen  # agreed pairs and ties both came through
