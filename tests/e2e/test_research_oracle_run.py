"""The research view of a real run in Chromium (issue 26): a small strapper run under the oracle teacher (cartpole,
in process, as ``preflab serve --teacher oracle`` runs it), its pseudo-label sample rendered by a render worker and
shown with confidence and the simulator's verdict, the review sorted by disagreement putting planted wrong labels
(oracle answers flipped in SQL after the fit) first, an oracle pair's clips rendered when it is opened, with strips
in sync with both clips, make-gold from its row, and excluding a planted wrong label from its row: flagged in SQL,
shown on the row, and turned by the run's teacher into a skip the learner takes in place of it (never asked again).
1280×800 screenshots go to docs/screenshots/research_view/."""

from __future__ import annotations

import math
import sqlite3
import threading
from pathlib import Path

import pytest
from sqlalchemy import select, update
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Label, Pair, Run
from app.store.users import create_user
from tests.e2e.test_label_flow import CHROMIUM_ARGS, FPS
from tests.e2e.test_research_view import CURSORS_JS

pytestmark = pytest.mark.slow

SHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots" / "research_view"
RUN = "oracle-run"
#: One feedback session of 10 oracle labels after 200 steps, then strapper's fit (teacher, 100 unlabeled pairs
#: pseudo-labeled at τ = 0.6, student): ~12 s on one core.
SETS = ["method=strapper", "steps=260", "seed_steps=100", "unsup_steps=100", "feedback_every=1000", "budget=10",
        "queries_per_session=10", "hidden_dim=16", "batch_size=32", "reward_hidden_dim=32", "reward_hidden_depth=2",
        "reward_updates=200", "reward_update_epochs=0", "semi_threshold=0.6", "eval_every=0", "eval_pairs=32",
        "threads=1"]  # fmt: skip
N_PLANTED = 2


@pytest.fixture
def oracle_run(tmp_path):
    """The run trained, its 20 pseudo-label pairs rendered, the two clearest oracle answers flipped (planted
    wrong labels); a render worker left running for pairs the page asks for, and a waitress server."""
    from waitress import create_server

    from app.render.worker import WorkerConfig, run_worker
    from app.runtime.human_teacher import OracleSQLTeacher
    from app.store.sql_sink import SQLSink
    from learner.config import apply_overrides, preset
    from learner.loop import Learner
    from learner.teachers import make_teacher

    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e")
    app = create_app(settings)
    engine = db.make_engine(settings.resolved().database_url)
    password = db.transact(engine, create_user, "res", "researcher")
    cfg = apply_overrides(preset("cpu", "cartpole_swingup"), SETS)
    with Session(engine) as s:
        s.add(Run(id=RUN, env="cartpole_swingup", method="strapper", teacher="oracle", status="running", budget=10))
        s.commit()
    teacher = OracleSQLTeacher(engine, RUN, "cartpole_swingup", cfg.loop.segment_length, make_teacher("oracle", 0))
    learner = Learner(cfg, teacher=teacher, sink=SQLSink(engine, RUN))
    learner.run()
    assert learner.fits == 1 and learner.labels_used == 10
    with Session(engine) as s:
        s.exec(update(Run).where(Run.id == RUN).values(status="finished"))  # research pairs render all the same
        s.commit()
    media = app.config["PREFLAB"].media_dir
    assert run_worker(str(engine.url), media, max_pairs=20) == 20  # the sample: 20 of the kept pseudo-labels
    with Session(engine) as s:
        gaps = sorted((abs(p.meta["return_left"] - p.meta["return_right"]), p.id)
                      for p in s.exec(select(Pair).where(Pair.run_id == RUN, Pair.labels_wanted == 0,
                                                         Pair.render_status == "imported")).scalars())  # fmt: skip
        planted = [pid for _, pid in gaps[-N_PLANTED:]]
        for lab in s.exec(select(Label).where(Label.pair_id.in_(planted))).scalars():
            lab.choice = {"left": "right", "right": "left"}[lab.choice]  # a known answer, flipped
            s.add(lab)
        s.commit()
    stop = threading.Event()
    worker = threading.Thread(target=run_worker, args=(str(engine.url), media, WorkerConfig(poll_s=0.2)),
                              kwargs={"stop": stop}, daemon=True)  # fmt: skip
    worker.start()
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{srv.effective_port}", "password": password, "db": engine.url.database,
           "planted": planted, "teacher": teacher}  # fmt: skip
    srv.close()
    stop.set()
    worker.join(timeout=30)
    engine.dispose()
    app.extensions["preflab.engine"].dispose()


CARDS_JS = """() => [...document.querySelectorAll('#pseudo-grid .pseudo-card')].map(c => ({
  id: c.dataset.pairId, agrees: c.dataset.agrees, wrong: c.classList.contains('wrong'),
  verdict: c.querySelector('.verdict').textContent, facts: c.querySelector('.pseudo-facts').textContent,
  ready: [...c.querySelectorAll('video')].map(v => v.readyState),
  t: [...c.querySelectorAll('video')].map(v => v.currentTime),
  border: getComputedStyle(c).borderTopColor}))"""


def test_an_oracle_strapper_run_on_the_research_view(oracle_run):
    from playwright.sync_api import sync_playwright

    srv = oracle_run
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(srv["url"] + f"/login?next=/research/review%3Frun%3D{RUN}")
        page.fill("input[name=username]", "res")
        page.fill("input[name=password]", srv["password"])
        page.click("button[type=submit]")
        page.wait_for_function("() => document.querySelectorAll('#review-table tbody tr').length === 10")
        # Sorted by disagreement, the planted wrong labels come first.
        top = [page.locator("#review-table tbody tr").nth(i).get_attribute("data-pair-id") for i in range(N_PLANTED)]
        assert sorted(top) == sorted(srv["planted"]), (top, srv["planted"])
        dis = [float(t) for t in page.locator("#review-table td.disagreement").all_inner_texts()]
        assert dis == sorted(dis, reverse=True) and min(dis[:N_PLANTED]) > 0.5 > max(dis[N_PLANTED:]), dis
        # The first row's oracle pair had no clips: opening it (the page does) renders them, then it plays.
        page.wait_for_function("() => document.querySelectorAll('#pair-view svg.strip').length === 4"
                               " && [...document.querySelectorAll('#pair-view video')].every("
                               "v => v.readyState >= 2 && v.currentTime > 0.3)", timeout=60_000)  # fmt: skip
        page.evaluate("() => window.scrollTo(0, document.getElementById('pair-title').offsetTop - 8)")
        page.locator("#pair-view .transport button").click()  # Pause: every cursor at the playhead's step
        page.wait_for_timeout(300)
        state = page.evaluate(CURSORS_JS)
        step = min(49, int(state["t"][0] * FPS))
        assert all(state["paused"]) and abs(state["t"][0] - state["t"][1]) <= 1.0 / FPS + 1e-3, state
        assert state["kinds"] == ["learned", "true"] * 2 and all(abs(s - step) <= 1 for s in state["steps"]), state
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "oracle_pair_1280x800.png"))
        first = page.locator("#review-table tbody tr").first
        gold = first.locator("button", has_text="Gold:")
        page.wait_for_function("() => [...document.querySelectorAll('#review-table tbody tr:first-child button')]"
                               ".some(b => b.textContent.startsWith('Gold:') && !b.disabled)")  # fmt: skip
        with page.expect_response(lambda r: r.url.endswith(f"/api/runs/{RUN}/gold")) as resp:
            gold.click()
        assert resp.value.status == 201
        page.wait_for_function("() => document.getElementById('review-status').textContent.includes('gold')")
        # The other planted wrong label, excluded from its row: the oracle's answer, judged wrong by the researcher.
        second = page.locator(f"#review-table tbody tr[data-pair-id='{top[1]}']")
        exclude = second.locator("button", has_text="Exclude")
        assert exclude.is_enabled() and "never asked again" in exclude.get_attribute("title")
        with page.expect_response(lambda r: r.url.endswith("/exclude")) as resp:
            exclude.click()
        assert resp.value.status == 200 and resp.value.json()["answered_as_skip"] is True
        page.wait_for_function(f"() => document.querySelector(\"#review-table tbody tr[data-pair-id='{top[1]}']\")"
                               ".classList.contains('excluded')")  # fmt: skip
        last = second.locator("button").last
        excluded_row = {"status": page.inner_text("#review-status"), "button": last.inner_text(),
                        "disabled": last.is_disabled(),
                        "style": second.evaluate("tr => getComputedStyle(tr.cells[0]).textDecorationLine")}  # fmt: skip
        page.evaluate("() => window.scrollTo(0, 0)")
        page.screenshot(path=str(SHOTS / "oracle_excluded_1280x800.png"))
        # The pseudo-label sample: 20 rendered cards, the teacher's wrong answers first and red.
        page.wait_for_function("() => document.querySelectorAll('#pseudo-grid .pseudo-card video').length === 40"
                               " && [...document.querySelectorAll('#pseudo-grid video')].every(v => v.readyState >= 2)",
                               timeout=30_000)  # fmt: skip
        cards = page.evaluate(CARDS_JS)
        summary = page.inner_text("#pseudo-summary")
        page.evaluate("() => window.scrollTo(0, document.getElementById('pseudo-title').offsetTop - 8)")
        page.wait_for_timeout(1000)  # clips scrolled into view paint their first frame (else black, on a busy CPU)
        page.screenshot(path=str(SHOTS / "pseudo_labels_1280x800.png"))
        card = page.locator("#pseudo-grid .pseudo-card").first
        card.locator("button", has_text="Play both").click()
        page.wait_for_timeout(700)
        playing = page.evaluate(CARDS_JS)[0]
        card.locator("button", has_text="Open with strips").click()
        page.wait_for_function("() => document.querySelectorAll('#pair-view svg.strip').length === 4 && document"
                               ".getElementById('pair-title').textContent.includes('pseudo-label')")  # fmt: skip
        opened = page.inner_text("#pair-view .belief")
        browser.close()
    assert not errors, errors
    con = sqlite3.connect(srv["db"])
    truth = dict(con.execute("SELECT pair_id, truth FROM pseudo_samples").fetchall())
    teacher = dict(con.execute("SELECT pair_id, p_teacher FROM pseudo_samples").fetchall())
    gold_of = con.execute("SELECT gold_of FROM pairs WHERE gold_answer IS NOT NULL").fetchall()
    pseudo_gold = con.execute("SELECT count(*) FROM pairs WHERE gold_of IN (SELECT pair_id FROM pseudo_samples)")
    assert pseudo_gold.fetchone() == (0,)
    con.close()
    assert len(cards) == 20 and set(truth) == {c["id"] for c in cards}
    assert all(len(c["ready"]) == 2 and min(c["ready"]) >= 2 for c in cards)  # both clips of every card loaded
    wrong = {pid for pid, y in truth.items() if y is not None and (teacher[pid] > 0.5) != (y == 1.0)}
    assert {c["id"] for c in cards if c["wrong"]} == wrong  # what SQL says, at a glance
    assert [c["wrong"] for c in cards] == sorted((c["wrong"] for c in cards), reverse=True)  # wrong ones first
    for c in cards:
        assert ("Teacher wrong" in c["verdict"]) == c["wrong"], c
        assert "confidence" in c["facts"] and "Student: P(left ≻ right)" in c["facts"], c
    if wrong:
        assert cards[0]["border"] != cards[-1]["border"], cards  # red, not the agreeing cards' border
    assert f"disagrees with {len(wrong)}" in summary and "20 of 20 rendered" in summary, summary
    assert summary.startswith("Fit 1 (env step ")
    assert playing["t"][0] > 0.2 and abs(playing["t"][0] - playing["t"][1]) < 0.15, playing  # both clips, together
    assert opened.startswith("Model (fit 1, env step "), opened
    assert gold_of == [(top[0],)], gold_of  # the first row's pair, made gold from its row
    # Excluded from its row: flagged in SQL, nothing reopened, the row says so, and the teacher takes it back.
    assert "learner drops it (a skip)" in excluded_row["status"] and excluded_row["button"] == "Excluded", excluded_row
    assert excluded_row["disabled"] and "line-through" in excluded_row["style"], excluded_row
    con = sqlite3.connect(srv["db"])
    flags = con.execute("SELECT excluded FROM labels WHERE pair_id = ?", (top[1],)).fetchall()
    kept = con.execute("SELECT count(*) FROM labels WHERE excluded = 0 AND source = 'oracle'").fetchone()
    pair = con.execute("SELECT labels_wanted, labels_count FROM pairs WHERE id = ?", (top[1],)).fetchone()
    con.close()
    assert flags == [(1,)] and kept == (9,) and pair == (0, 0), (flags, kept, pair)
    teacher = srv["teacher"]
    assert teacher.withdrawn() == [top[1]] and teacher.withdrawn() == []  # the learner is told, once
    ((pid, y),) = teacher.poll()  # and at its next poll it gets a skip for the pair, nothing more
    assert pid == top[1] and math.isnan(y) and teacher.poll() == []
