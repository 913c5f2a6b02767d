"""The first ten minutes (issue 29), lived end to end: the real ``preflab serve`` on a fresh SQLite file (web
server, render workers, learner), headless Chromium for a researcher and two annotators.

1. The researcher logs in with the printed one-time password, chooses their own, stops the run serve made,
   adds two annotator accounts and uses "Create and start" for a human-taught run (all on the dashboard).
2. The first annotator logs in, waits (the page says why), reads the task; the first pair must come within
   30 s of the click on "Create and start".
3. Ten pairs answered with keys and clicks, one undone (U), one changed from "Your last answers"; the history
   lists what was answered; "Done for now" counts ten; SQLite holds the same ten answers.
4. The researcher turns check pairs on (the dashboard's form) and marks two; the second annotator, on a
   phone, answers both wrong and is told why: their score and, per check, their answer and the expected one.
5. Screenshots at 1280×800 and 375×740 go to ``docs/screenshots/first_ten_minutes/``.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import time
from pathlib import Path

import pytest

from app.bench.serve import ServeProcess
from app.store.instructions import DEFAULT_INSTRUCTIONS
from app.store.queries import SWAP_CHOICE, shown_swapped
from tests.e2e.test_label_flow import CHROMIUM_ARGS, UNLOCKED

pytestmark = pytest.mark.slow

SHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots" / "first_ten_minutes"
ENV, UNDO_S, FIRST_PAIR_S = "cartpole_swingup", 10, 30.0
NAMES = {"left": "Left", "right": "Right", "equal": "Equal", "skip": "Can't tell"}
KEYS = {"ArrowLeft": "left", "ArrowRight": "right", "ArrowUp": "equal", "=": "equal", "s": "skip",
        "ArrowDown": "skip"}  # fmt: skip  (static/label.js's shortcut keys)
DESKTOP, PHONE = {"width": 1280, "height": 800}, {"width": 375, "height": 740}
BOXES = "es => es.map(e => { const r = e.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; })"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """``preflab serve`` (its own run: cartpole, pebble, human) and one Chromium; a dict the tests share."""
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    inst = tmp_path_factory.mktemp("first10") / "instance"
    srv = ServeProcess(inst, ["--env", ENV, "--method", "pebble", "--undo-seconds", str(UNDO_S)]).start()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        state = {"srv": srv, "url": srv.url, "db": str(inst / "preflab.sqlite"), "browser": browser, "errors": []}
        try:
            yield state
        finally:
            browser.close()
            code = srv.stop()
    assert code == 0, "\n".join(srv.lines[-30:])
    assert not state["errors"], state["errors"]


def sql(db: str, query: str, *args) -> list[tuple]:
    con = sqlite3.connect(db, timeout=30)
    try:
        return con.execute(query, args).fetchall()
    finally:
        con.close()


def new_page(lab, viewport: dict, **context):
    page = lab["browser"].new_context(viewport=viewport, **context).new_page()
    page.on("pageerror", lambda e: lab["errors"].append(f"{page.url}: {e}"))
    return page


def shot(page, name: str, **kw) -> None:
    page.screenshot(path=str(SHOTS / f"{name}.png"), **kw)


def log_in(page, lab, name: str, password: str) -> None:
    page.goto(lab["url"] + "/login")
    page.fill("input[name=username]", name)
    page.fill("input[name=password]", password)
    page.click("form.login button[type=submit]")


def test_researcher_creates_and_starts_a_run(lab):
    """Printed password -> own password -> dashboard; stop serve's run; two accounts; "Create and start"."""
    res = new_page(lab, DESKTOP)
    lab["res"] = res
    log_in(res, lab, "researcher", lab["srv"].password)
    res.wait_for_url("**/account/password")
    own = lab["srv"].password + "-mine"
    res.fill("input[name=current]", lab["srv"].password)
    res.fill("input[name=new]", own)
    res.fill("input[name=confirm]", own)
    res.click("form.login button[type=submit]")  # not the top bar's "Log out"
    res.click("text=Go on")
    res.wait_for_url("**/research")
    served = res.locator("#runs tbody tr").first  # the run `preflab serve` made and started
    served.wait_for()
    assert "running" in served.inner_text() and ENV in served.inner_text(), served.inner_text()
    res.once("dialog", lambda d: d.accept())  # Stop asks first
    served.get_by_role("button", name="Stop").click()
    res.wait_for_function("() => document.getElementById('run-status').textContent.includes(': stopped')")

    for name in ("ann", "bob"):  # accounts for the annotators; the password is shown once, on the page
        res.fill("#new-user input[name=name]", name)
        res.click("#new-user button[type=submit]")
        res.wait_for_function(f"() => document.getElementById('data-status').textContent.startsWith('Account {name}')")
        lab[name] = re.search(r"password: (\S+)$", res.inner_text("#data-status").strip()).group(1)

    res.select_option("#new-run select[name=env]", ENV)
    res.select_option("#new-run select[name=method]", "pebble")
    res.select_option("#new-run select[name=teacher]", "human")
    res.fill("#new-run input[name=budget]", "30")
    with res.expect_response(lambda r: r.request.method == "POST" and r.url.endswith("/start")) as started:
        lab["t_start"] = time.monotonic()
        res.click("#new-run button[value=start]")
    assert started.value.status == 200, started.value.text()
    run = started.value.json()
    lab["run"] = run["run_id"]
    assert (run["env"], run["method"], run["teacher"], run["status"], run["budget"]) == (
        ENV, "pebble", "human", "running", 30)  # fmt: skip
    res.wait_for_function("() => document.getElementById('run-status').textContent.includes(': running')")
    row = res.locator("#runs tbody tr", has_text=lab["run"])
    res.wait_for_function(f"() => [...document.querySelectorAll('#runs tbody tr')].some(tr => tr.textContent"
                          f".includes('{lab['run']}') && tr.textContent.includes('running'))")  # the table's poll
    assert row.get_by_role("button", name="Start").is_disabled() and row.get_by_role("button", name="Stop").is_enabled()
    # The new run is the one the dashboard now shows: its row marked, its settings form, its export.
    run_id = lab["run"]
    res.wait_for_function(f"() => document.getElementById('instruction-run').textContent === '{run_id}'"
                          " && document.querySelector('#runs tbody tr.selected')?.textContent"
                          f".includes('{run_id}')", timeout=30_000)  # fmt: skip  (the table re-renders on polls)
    statuses = {r["run_id"]: r["status"] for r in res.request.get(lab["url"] + "/api/runs").json()}
    assert sorted(statuses.values()) == ["running", "stopped"] and statuses[lab["run"]] == "running", statuses
    res.evaluate("window.scrollTo(0, 0)")
    shot(res, "01_dashboard_run_started_1280x800")


def answer(page, how: str, watch: bool = True, times: list | None = None) -> str:
    """Answer the pair on screen with a key (``key:X``) or a click (``click:CHOICE``); returns its id.
    ``times`` gets (watched, response_ms sent, clip duration s) of each answer."""
    page.wait_for_function("() => document.querySelectorAll('#clips video').length === 2", timeout=60_000)
    pid = page.get_attribute("#labeler", "data-pair-id")
    if watch:
        page.wait_for_function(UNLOCKED, timeout=30_000)  # both clips played through once
    duration = page.evaluate("() => document.querySelector('#clips video').duration")
    kind, what = how.split(":", 1)
    with page.expect_response(lambda r: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
        if kind == "key":
            page.keyboard.press(what)
        else:
            page.click(f"[data-choice={what}]")
    assert resp.value.status == 201, (how, resp.value.status, resp.value.text())
    if times is not None:
        times.append((watch, resp.value.request.post_data_json["response_ms"], duration))
    page.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'"
                           " || !document.getElementById('empty').hidden", timeout=30_000)  # fmt: skip
    return pid


def test_annotator_first_pair_ten_labels_undo_change_history_done(lab):
    assert "run" in lab, "the researcher's part did not run"
    ann = new_page(lab, DESKTOP)
    log_in(ann, lab, "ann", lab["ann"])
    ann.wait_for_url(lab["url"] + "/")
    waits: list[str] = []  # what the page says while no pair is there
    while time.monotonic() - lab["t_start"] < 3 * FIRST_PAIR_S and not ann.is_visible("#intro"):
        if ann.is_visible("#empty") and (said := ann.inner_text("#empty-why").strip()) and said not in waits:
            waits.append(said)
            if len(waits) == 1:
                shot(ann, "02_annotator_waiting_for_first_pair_1280x800")
        ann.wait_for_timeout(200)
    first_pair_s = time.monotonic() - lab["t_start"]
    print(f"\nfirst pair {first_pair_s:.1f} s after 'Create and start'; the page said meanwhile: {waits}")
    assert ann.is_visible("#intro"), f"no pair {first_pair_s:.0f} s after Start; the page said {waits}"
    assert first_pair_s <= FIRST_PAIR_S, (first_pair_s, waits)
    # The task comes first, with the env's instruction and the undo window.
    assert ann.inner_text("#intro-title") == f"Task: {ENV}"
    assert ann.inner_text("#intro-text") == DEFAULT_INSTRUCTIONS[ENV]
    assert f"for {UNDO_S} s" in ann.inner_text("#intro-checks") and ann.is_hidden("#answers")
    # The queue line counts the pair behind the task box (it said "0 pairs left" before issue 29's fix).
    ann.wait_for_function("() => /^Today: 0 labeled · [1-9]/.test(document.getElementById('progress').textContent)")
    shot(ann, "03_task_box_1280x800")
    ann.keyboard.press("Enter")
    ann.wait_for_selector("#intro", state="hidden")
    assert ann.inner_text("#task") == f"{ENV} · {DEFAULT_INSTRUCTIONS[ENV]}"

    posted: list[str] = []
    ann.on("request", lambda r: posted.append(r.url) if r.method == "POST" and r.url.endswith("/label") else None)
    ann.wait_for_function("() => document.querySelectorAll('#clips video').length === 2")
    ann.keyboard.press("ArrowLeft")  # too early: the clips have not played through
    ann.wait_for_function("() => document.getElementById('status-text').textContent.startsWith('Watch both')")
    early = ann.inner_text("#status-text")
    (early_box,) = ann.eval_on_selector_all("#status-text", BOXES)
    print(f"early-key message {early!r} at y={early_box[1]:.0f}..{early_box[3]:.0f} px of 800")
    shot(ann, "04_labeling_early_key_feedback_1280x800")
    assert early == "Watch both clips to the end first." and not posted
    assert 0 <= early_box[1] and early_box[3] <= DESKTOP["height"], early_box  # on screen, not below the fold

    answers: dict[str, str] = {}  # pair id -> what I pressed (as shown to me), the answers that stand
    order: list[str] = []  # pair ids in the order of the standing answers

    def keep(pid: str, choice: str) -> None:
        answers[pid] = choice
        if pid in order:
            order.remove(pid)
        order.append(pid)

    # 1. ← then U (undo), answered again with the mouse (seen already: no second watching)
    a = answer(ann, "key:ArrowLeft")
    ann.wait_for_function(UNLOCKED)
    shot(ann, "05_labeling_saved_with_undo_1280x800")
    with ann.expect_response(lambda r: r.url.endswith(f"/api/pairs/{a}/undo")) as resp:
        ann.keyboard.press("u")
    assert resp.value.status == 200
    ann.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId === '{a}'")
    assert "taken back" in ann.inner_text("#status-text") and ann.inner_text("#task").startswith(ENV)
    keep(answer(ann, "click:right", watch=False), "right")
    # 2.-4. ↑ (equal), a click on Left, S (can't tell); the phone's view of the page meanwhile
    keep(answer(ann, "key:ArrowUp"), "equal")
    keep(answer(ann, "click:left"), "left")
    ann.set_viewport_size(PHONE)
    ann.wait_for_function(UNLOCKED, timeout=30_000)
    shot(ann, "06_labeling_resized_to_375x740")
    lab["ann_phone"] = ann.eval_on_selector_all("#clips video, #answers button", BOXES)
    ann.set_viewport_size(DESKTOP)
    d = answer(ann, "key:s")
    keep(d, "skip")
    # 5. a click on Equal; then "Your last answers" (mouse) and change the one before it (the skip)
    keep(answer(ann, "click:equal"), "equal")
    ann.click("#history summary")
    ann.wait_for_function("() => document.querySelectorAll('#history-list li').length === 5")
    before = ann.locator("#history-list li").nth(1)
    assert "you chose Can't tell" in before.inner_text(), before.inner_text()
    with ann.expect_response(lambda r: r.url.endswith(f"/api/pairs/{d}/undo")) as resp:
        before.get_by_role("button", name="Change this answer").click()
    assert resp.value.status == 200, resp.value.text()
    ann.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId === '{d}'")
    keep(answer(ann, "key:ArrowRight", watch=False), "right")  # the keys still work after the toggle
    # 6.-10. = , a click on Right, ↓, a click on Left, → : ten pairs in all
    times: list = []
    for how in ("key:=", "click:right", "key:ArrowDown", "click:left", "key:ArrowRight"):
        kind, what = how.split(":", 1)
        keep(answer(ann, how, times=times), KEYS[what] if kind == "key" else what)
    assert len(answers) == len(order) == 10, answers
    # A response time runs from the pair's first moment on screen, so a watched pair's includes the watching.
    assert all(w and ms >= 900 * d for w, ms, d in times), times

    ann.wait_for_function("() => document.querySelectorAll('#history-list li').length === 10", timeout=15_000)
    heads = ann.eval_on_selector_all("#history-list li > p", "ps => ps.map(p => p.textContent)")
    listed = [re.search(r"you chose (Left|Right|Equal|Can't tell)", h).group(1) for h in heads]
    assert listed == [NAMES[answers[p]] for p in reversed(order)], (listed, heads)  # newest first
    marked = ann.eval_on_selector_all("#history-list li", "ls => ls.map(l => l.querySelectorAll('.chosen').length)")
    assert marked == [1 if answers[p] in ("left", "right") else 0 for p in reversed(order)], marked
    ann.locator("#history").scroll_into_view_if_needed()
    shot(ann, "07_history_1280x800")
    ann.evaluate("window.scrollTo(0, 0)")
    ann.wait_for_function("() => document.getElementById('progress').textContent.startsWith('Today: 10 labeled')",
                          timeout=15_000)  # fmt: skip
    progress = ann.inner_text("#progress")
    ann.click("#done")
    ann.wait_for_selector("#summary:not([hidden])")
    summary = ann.inner_text("#summary-text")
    shot(ann, "08_done_for_now_1280x800")
    print("progress:", progress, "| done for now:", summary)
    assert re.match(r"^Today: 10 labels, median \d+\.\d s per label\. Thank you!$", summary), summary
    assert ann.is_hidden("#answers") and ann.is_hidden("#clips")
    # Paused means paused: no stale "Saved", no waiting box, no second "Done for now" behind the card.
    assert ann.is_hidden("#empty") and ann.is_hidden("#done") and ann.inner_text("#status-text") == ""

    rows = sql(lab["db"], "SELECT l.pair_id, l.choice, l.swapped, p.run_id FROM labels l JOIN annotators a"
               " ON a.id = l.annotator_id JOIN pairs p ON p.id = l.pair_id WHERE a.name = 'ann' ORDER BY l.id")
    assert {r[3] for r in rows} == {lab["run"]}  # the stopped run served nothing
    assert [r[0] for r in rows] == order  # the undone and the changed answer stand once each, re-answered last
    assert {r[0]: SWAP_CHOICE[r[1]] if r[2] else r[1] for r in rows} == answers  # stored in the learner's order
    lab["ann_pairs"] = order


def test_failed_check_pairs_say_why_on_a_phone(lab):
    assert "ann_pairs" in lab, "the first annotator's part did not run"
    res = lab["res"]
    res.bring_to_front()
    # Check pairs on (the dashboard's form, already on the new run): the first 2 pairs qualify, both must be right.
    res.locator("#runs tbody tr.selected", has_text=lab["run"]).wait_for()
    res.fill("#gold-first", "2")
    res.fill("#gold-pass", "2")
    with res.expect_response(lambda r: r.url.endswith(f"/api/runs/{lab['run']}/labeling")) as resp:
        res.click("#instruction-form button[type=submit]")
    assert resp.value.status == 200 and (resp.value.json()["gold_first"], resp.value.json()["gold_pass"]) == (2, 2)
    # The dashboard has no control to mark a pair as gold: the researcher's session calls the API it documents.
    csrf = res.get_attribute('meta[name="csrf-token"]', "content")
    gold = {}  # gold pair id -> its answer in the learner's order
    for pid, want in zip(lab["ann_pairs"][:2], ("left", "right")):
        r = res.request.post(lab["url"] + f"/api/runs/{lab['run']}/gold", data=json.dumps({"pair_id": pid,
                             "answer": want}), headers={"X-CSRFToken": csrf, "Content-Type": "application/json"})
        assert r.status == 201, r.text()
        gold[r.json()["gold_pair_id"]] = want

    secret = os.environ.get("SECRET_KEY") or sql(lab["db"], "SELECT value FROM shared_secrets")[0][0]
    bob = new_page(lab, PHONE, is_mobile=True, has_touch=True)
    log_in(bob, lab, "bob", lab["bob"])
    bob.wait_for_selector("#intro:not([hidden])", timeout=30_000)
    bob.tap("#intro-start")
    ((bob_id,),) = sql(lab["db"], "SELECT id FROM annotators WHERE name = 'bob'")
    checks = []  # (my answer, the expected one), as shown to me
    for i in range(2):
        bob.wait_for_function("() => document.querySelectorAll('#clips video').length === 2", timeout=30_000)
        pid = bob.get_attribute("#labeler", "data-pair-id")
        assert pid in gold, (pid, gold)  # a new annotator's first pairs are the check pairs
        if i == 0:
            boxes = bob.eval_on_selector_all("#clips video, #answers button", BOXES)
            shot(bob, "09_labeling_phone_touch_375x740")
        bob.wait_for_function(UNLOCKED, timeout=30_000)
        expected = SWAP_CHOICE[gold[pid]] if shown_swapped(secret, bob_id, pid) else gold[pid]
        wrong = SWAP_CHOICE[expected]  # the other clip
        with bob.expect_response(lambda r, pid=pid: r.url.endswith(f"/api/pairs/{pid}/label")) as resp:
            bob.tap(f"[data-choice={wrong}]")
        assert resp.value.status == 201
        checks.append((wrong, expected))
        bob.wait_for_function(f"() => document.getElementById('labeler').dataset.pairId !== '{pid}'"
                              " || !document.getElementById('empty').hidden", timeout=30_000)  # fmt: skip
    # Judged once the answers can no longer be undone; meanwhile the page says they are being checked.
    bob.wait_for_function("() => document.getElementById('labeler').dataset.emptyReason === 'not_qualified'",
                          timeout=(3 * UNDO_S + 20) * 1000)  # fmt: skip
    why = bob.inner_text("#empty-why")
    bob.wait_for_function("() => document.querySelectorAll('#checks-list li').length === 2")
    said = bob.eval_on_selector_all("#checks-list li > p", "ps => ps.map(p => p.textContent)")
    shot(bob, "10_failed_checks_phone_375x740", full_page=True)
    bob.set_viewport_size(DESKTOP)
    shot(bob, "11_failed_checks_1280x800", full_page=True)
    print("told:", why, said)
    assert why == ("Your first pairs were check pairs with a known answer: you answered 0 of 2 as expected "
                   "(2 of 2 needed), so this run does not use your answers for now. Below is what each check "
                   "expected; the researcher can let you in."), why  # fmt: skip
    assert said == [f"Check {i + 1}: you chose {NAMES[y]}, expected {NAMES[e]} ✗" for i, (y, e) in enumerate(checks)]
    assert bob.is_hidden("#clips") and bob.is_hidden("#answers")
    # The researcher sees the same verdict, with what to do about it.
    row = res.locator("#agreement tbody tr", has_text="bob")
    res.wait_for_function("() => [...document.querySelectorAll('#agreement tbody tr')].some(tr =>"
                          " tr.textContent.startsWith('bob') && tr.textContent.includes('failed'))", timeout=15_000)
    assert row.locator("td").nth(7).inner_text() == "0 % (0/2)"
    assert all(row.get_by_role("button", name=n).is_visible() for n in ("Let in", "Re-test"))

    # The phone compares: both clips side by side, every answer button on screen without scrolling (issue 29).
    for name, got in (("touch phone", boxes), ("desktop page resized", lab["ann_phone"])):
        clips, buttons = got[:2], got[2:]
        assert abs(clips[0][1] - clips[1][1]) < 1 and clips[0][2] <= clips[1][0], (name, got)
        assert all(b[3] <= PHONE["height"] and b[2] <= PHONE["width"] for b in clips + buttons), (name, got)
