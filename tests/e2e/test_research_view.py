"""The research view in a real Chromium (issue 26): the review of labels sorted by disagreement puts a planted
wrong answer first, the model's per-step reward under both clips follows the shared playhead, make-gold and
exclude from a row take effect; a 1280×800 screenshot goes to docs/screenshots/research_view/."""

from __future__ import annotations

import sqlite3
import threading
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Annotator, Pair, Run
from app.store.payload import encode_payload
from app.store.queries import SWAP_CHOICE, claim_next, shown_swapped, submit_label
from app.store.sql_sink import SQLSink
from app.store.users import create_user
from tests.e2e.test_label_flow import CHROMIUM_ARGS, FPS, walker_segments

pytestmark = pytest.mark.slow

SHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots" / "research_view"
N_POOL, N_SHOWN = 24, 4  # pairs the reward model is fitted on; of them, rendered and answered by a person


def _batch(segs):
    from learner.types import PairBatch, SegmentBatch

    def side(ss):
        return SegmentBatch(np.stack([s["obs"] for s in ss]).astype(np.float32),
                            np.stack([s["actions"] for s in ss]).astype(np.float32),
                            np.stack([s["true_rewards"] for s in ss]).astype(np.float32),
                            np.arange(len(ss), dtype=np.int64))  # fmt: skip

    return PairBatch(side(segs[0::2]), side(segs[1::2]))


@pytest.fixture
def research_server(tmp_path):
    """Four rendered walker pairs of run e2e, answered by ``ann`` (the clearest one the wrong way); the reward
    model fitted on the oracle's labels of 24 pairs (those four among them) and its beliefs stored by the
    learner's SQL sink; a waitress server."""
    from waitress import create_server

    from app.render.worker import run_worker
    from learner.beliefs import pair_beliefs
    from learner.config import RewardConfig, SemiConfig
    from learner.metrics import Beliefs
    from learner.reward_model import RewardEnsemble
    from learner.semi import train_reward
    from learner.teachers import ScriptedTeacher, TeacherConfig

    settings = Settings(instance_path=tmp_path / "instance", secret_key="e2e", undo_seconds=4)
    app = create_app(settings)
    engine = db.make_engine(settings.resolved().database_url)
    res_password = db.transact(engine, create_user, "res", "researcher")
    db.transact(engine, create_user, "ann", "annotator")
    segs = walker_segments(2 * N_POOL)
    pairs = _batch(segs)
    y = ScriptedTeacher(TeacherConfig(), seed=0).label(pairs)
    model = RewardEnsemble(pairs.left.obs.shape[2], pairs.left.actions.shape[2],
                           RewardConfig(reward_hidden_dim=64, reward_hidden_depth=2), seed=0)  # fmt: skip
    train_reward("pebble", model, pairs, y, None, SemiConfig(), np.random.default_rng(0), updates=400)
    now = datetime.now(timezone.utc) - timedelta(minutes=5)
    ids = [f"e2e-{i}" for i in range(N_SHOWN)]
    with Session(engine) as s:
        s.add(Run(id="e2e", env="walker_walk", method="pebble", status="running", budget=10, gold_first=0))
        s.flush()
        for i, pid in enumerate(ids):
            arrays = {f"{side}_{k}": v for side, seg in (("left", segs[2 * i]), ("right", segs[2 * i + 1]))
                      for k, v in seg.items()}  # fmt: skip
            s.add(Pair(id=pid, run_id="e2e", env="walker_walk", segment_length=50, payload=encode_payload(arrays),
                       render_status="pending", fps=FPS, created_at=now + timedelta(seconds=i)))  # fmt: skip
        s.commit()
    assert run_worker(str(engine.url), app.config["PREFLAB"].media_dir, max_pairs=N_SHOWN) == N_SHOWN
    gap = np.abs(pairs.left.true_rewards.sum(1) - pairs.right.true_rewards.sum(1))[:N_SHOWN]
    planted = ids[int(np.argmax(gap))]
    with Session(engine) as s:
        uid = s.exec(select(Annotator.id).where(Annotator.name == "ann")).scalar_one()
    for _ in ids:  # ann presses the side showing the oracle's answer, except on the planted pair
        pair = db.transact(engine, claim_next, uid, now, 300)
        truth = "left" if y[ids.index(pair.id)] == 1.0 else "right"
        answer = SWAP_CHOICE[truth] if pair.id == planted else truth
        swapped = shown_swapped("e2e", uid, pair.id)
        db.transact(engine, submit_label, pair.id, uid, SWAP_CHOICE[answer] if swapped else answer, now, None, swapped)
    SQLSink(engine, "e2e").write_beliefs(Beliefs(ids, *pair_beliefs(model, pairs.take(np.arange(N_SHOWN))),
                                                 fit=3, env_step=12_000))  # fmt: skip
    srv = create_server(app, host="127.0.0.1", port=0, threads=4)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{srv.effective_port}", "password": res_password, "db": engine.url.database,
           "planted": planted, "ids": ids}  # fmt: skip
    srv.close()
    engine.dispose()
    app.extensions["preflab.engine"].dispose()


CURSORS_JS = """() => {
  const view = document.getElementById('pair-view');
  const vids = [...view.querySelectorAll('video')];
  const strips = [...view.querySelectorAll('svg.strip')];
  return {t: vids.map(v => v.currentTime), ready: vids.map(v => v.readyState), paused: vids.map(v => v.paused),
          steps: strips.map(s => Number(s.dataset.step)), kinds: strips.map(s => s.dataset.kind),
          x: strips.map(s => Number(s.querySelector('.cursor').getAttribute('x1'))),
          sides: strips.map(s => s.closest('figure').dataset.side)};
}"""


def _log_in_to_review(page, srv) -> None:
    """Log the researcher in through the form, landing on the review of run e2e."""
    page.goto(srv["url"] + "/login?next=/research/review%3Frun%3De2e")
    page.fill("input[name=username]", "res")
    page.fill("input[name=password]", srv["password"])
    page.click("button[type=submit]")


def test_review_strips_follow_the_playhead_and_rows_act(research_server):
    from playwright.sync_api import sync_playwright

    srv = research_server
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        _log_in_to_review(page, srv)
        page.wait_for_function("() => document.querySelectorAll('#review-table tbody tr').length === 4")
        first = page.locator("#review-table tbody tr").first
        assert first.get_attribute("data-pair-id") == srv["planted"]  # the wrong answer comes first
        dis = [float(t) for t in page.locator("#review-table td.disagreement").all_inner_texts()]
        assert dis == sorted(dis, reverse=True) and dis[0] > 0.5 > dis[1], dis
        # The first row's pair plays below the table: both clips, two strips under each, cursors in step.
        page.wait_for_function("() => document.querySelectorAll('#pair-view svg.strip').length === 4"
                               " && [...document.querySelectorAll('#pair-view video')].every("
                               "v => v.readyState >= 2 && v.currentTime > 0.3)", timeout=20_000)  # fmt: skip
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "review_table_1280x800.png"))  # the rows, the worst answer first
        page.evaluate("() => window.scrollTo(0, document.getElementById('pair-title').offsetTop - 8)")
        steps_seen = set()
        for i in range(4):  # paused at three points of play, then scrubbed to 90 %: every cursor at the playhead
            toggle = page.locator("#pair-view .transport button")
            if i < 3:
                toggle.click()  # Pause
            else:
                page.evaluate("() => { const s = document.querySelector('#pair-view input[type=range]');"
                              " s.value = '900'; s.dispatchEvent(new Event('input')); }")  # fmt: skip
            page.wait_for_timeout(300)  # frames for the cursor (and the right clip) to follow the paused playhead
            state = page.evaluate(CURSORS_JS)
            step = min(49, int(state["t"][0] * FPS))
            assert all(state["paused"]) and abs(state["t"][0] - state["t"][1]) <= 1.0 / FPS + 1e-3, state
            assert state["sides"] == ["left", "left", "right", "right"] and state["kinds"] == ["learned", "true"] * 2
            assert all(abs(s - step) <= 1 for s in state["steps"]), state  # every strip at the playhead's step
            assert max(state["x"]) - min(state["x"]) < 1e-6, state
            steps_seen.add(state["steps"][0])
            if i == 0:
                page.screenshot(path=str(SHOTS / "review_pair_1280x800.png"))  # the first row's pair, paused
            if i < 2:
                toggle.click()  # Play on
                page.wait_for_timeout(400)
        assert len(steps_seen) >= 3 and max(steps_seen) >= 43, steps_seen  # it moved; the scrub reached 90 %
        belief = page.inner_text("#pair-view .belief")
        answers = page.inner_text("#pair-view .answers-list")
        # Make the planted pair gold with its (wrong) answer, then exclude that answer: both take effect.
        with page.expect_response(lambda r: r.url.endswith("/api/runs/e2e/gold")) as resp:
            first.locator("button", has_text="Gold:").click()
        assert resp.value.status == 201
        page.wait_for_function("() => document.getElementById('review-status').textContent.includes('gold')")
        row = page.locator(f"#review-table tbody tr[data-pair-id='{srv['planted']}']")
        with page.expect_response(lambda r: r.url.endswith("/exclude")) as resp:
            row.locator("button", has_text="Exclude").click()
        assert resp.value.status == 200
        page.wait_for_function("() => document.querySelector('#review-table tbody tr.excluded') !== null")
        # The row's link: the same pair on a page of its own (static/pair.js), the excluded answer struck out.
        row.locator("a").click()
        page.wait_for_function("() => document.querySelectorAll('#pair-view svg.strip').length === 4"
                               " && document.querySelector('#pair-view .answers-list li.excluded') !== null")
        own = page.inner_text("#pair-view .belief")
        browser.close()
    assert own.startswith(belief) and "gold answer" in own, (own, belief)  # made gold since
    assert not errors, errors
    assert belief.startswith("Model (fit 3, env step 12,000): P(left ≻ right) = "), belief
    assert "ann: pressed" in answers and "model P(their left ≻ their right)" in answers, answers
    con = sqlite3.connect(srv["db"])
    gold = con.execute("SELECT gold_answer FROM pairs WHERE gold_of = ?", (srv["planted"],)).fetchall()
    excluded = con.execute("SELECT excluded FROM labels WHERE pair_id = ?", (srv["planted"],)).fetchall()
    reopened = con.execute("SELECT labels_count FROM pairs WHERE id = ?", (srv["planted"],)).fetchone()
    con.close()
    assert len(gold) == 1 and gold[0][0] in ("left", "right") and excluded == [(1,)] and reopened == (0,)


PICKER_JS = """() => ({value: document.getElementById('pseudo-fit').value,
  options: [...document.getElementById('pseudo-fit').options].map(o => o.value),
  fit: document.getElementById('pseudo-grid').dataset.fit,
  cards: [...document.querySelectorAll('#pseudo-grid .pseudo-card')].map(c => c.dataset.pairId),
  summary: document.getElementById('pseudo-summary').textContent,
  note: document.getElementById('pseudo-kept').textContent, focused: document.activeElement.id})"""


def test_an_earlier_fits_pseudo_labels_are_picked_with_the_keyboard(research_server):
    """The kept fits' samples (the newest five) are listed by the picker; arrow keys on it show an earlier fit's
    cards, which stay put while a new fit lands; a fit pruned meanwhile falls back to the newest and says so."""
    from playwright.sync_api import sync_playwright

    from app.store.pseudo import KEEP_SAMPLE_FITS
    from tests.app.web.test_review import pseudo_sample

    srv = research_server
    engine = db.make_engine(f"sqlite:///{srv['db']}")
    sink = SQLSink(engine, "e2e")
    for fit in range(1, 8):  # fits 3-7 kept; their pairs stay pending (no render worker here): cards say so
        sink.write_pseudo_labels(pseudo_sample(n=2, fit=fit))
    with Session(engine) as s:
        from app.store.models import PseudoSample

        by_fit = {f: set(s.exec(select(PseudoSample.pair_id).where(PseudoSample.fit == f)).scalars()) for f in range(8)}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error"
                and "/pseudo?fit=" not in m.location.get("url", "") else None)  # the pruned fit's 404, expected
        page.on("pageerror", lambda e: errors.append(str(e)))
        _log_in_to_review(page, srv)
        page.wait_for_function("() => document.getElementById('pseudo-fit').options.length === 6")
        newest = page.evaluate(PICKER_JS)
        assert newest["options"] == ["", "7", "6", "5", "4", "3"] and newest["value"] == "" and newest["fit"] == "7"
        assert f"5 kept: a run keeps the samples of its newest {KEEP_SAMPLE_FITS} fits" in newest["note"], newest
        assert set(newest["cards"]) == by_fit[7] and newest["summary"].startswith("Fit 7 (env step"), newest
        page.get_by_label("Sample of").focus()  # the picker, by its label
        for _ in range(3):
            page.keyboard.press("ArrowDown")  # the newest -> 7 -> 6 -> 5
        page.wait_for_function("() => document.getElementById('pseudo-grid').dataset.fit === '5'")
        five = page.evaluate(PICKER_JS)
        assert five["value"] == "5" and five["focused"] == "pseudo-fit" and set(five["cards"]) == by_fit[5], five
        assert five["summary"].startswith("Fit 5 (an earlier fit; the newest is 7)"), five
        page.keyboard.press("End")  # the oldest kept
        page.wait_for_function("() => document.getElementById('pseudo-grid').dataset.fit === '3'")
        assert set(page.evaluate(PICKER_JS)["cards"]) == by_fit[3]
        sink.write_pseudo_labels(pseudo_sample(n=2, fit=8))  # a new fit lands: fit 3's sample is pruned
        page.wait_for_function("() => document.getElementById('pseudo-grid').dataset.fit === '8'", timeout=10_000)
        back = page.evaluate(PICKER_JS)
        assert back["value"] == "" and back["options"] == ["", "8", "7", "6", "5", "4"], back
        assert back["note"].startswith("Fit 3's sample was pruned since; showing the newest."), back
        page.keyboard.press("ArrowDown")
        page.keyboard.press("ArrowDown")  # 8 -> 7: stays on 7 though 8 is newer
        page.wait_for_function("() => document.getElementById('pseudo-grid').dataset.fit === '7'")
        page.wait_for_timeout(2500)  # a poll later (pending pairs: every 2 s) it is still fit 7
        seven = page.evaluate(PICKER_JS)
        browser.close()
    engine.dispose()
    assert seven["fit"] == "7" and seven["value"] == "7" and set(seven["cards"]) == by_fit[7], seven
    assert not errors, errors
