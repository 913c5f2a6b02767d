"""app/store/review.py and exclude_label on a real SQLite file: sorted in SQL, filtered, paged; planted label
errors come first; one answer excluded reaches the learner as a withdrawal."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select
from sqlmodel import Session

from app.runtime.human_teacher import HumanTeacher, OracleSQLTeacher
from app.store.engine import transact
from app.store.gold import make_gold
from app.store.models import Label, Pair
from app.store.queries import SWAP_CHOICE, claim_next, shown_swapped, submit_label
from app.store.review import ReviewQuery, review
from app.store.sql_sink import SQLSink
from app.store.users import exclude_label
from learner.beliefs import pair_beliefs
from learner.config import RewardConfig, SemiConfig
from learner.metrics import Beliefs
from learner.reward_model import RewardEnsemble
from learner.semi import train_reward
from learner.teachers import ScriptedTeacher, TeacherConfig
from learner.types import CHOICE_TO_Y, PairBatch, SegmentBatch
from tests.app.runtime.test_human_teacher import ACT, OBS, STATE, H, batch, make_ready, run, user_ids  # noqa: F401
from tests.app.store.test_postgres import pg_server, pg_url  # noqa: F401 - the fixtures
from tests.app.store.test_store_beliefs import beliefs_for

SECRET = "review-secret"


def known_reward_pairs(n: int, seed: int = 0) -> PairBatch:
    """Pairs whose true per-step reward is a fixed linear function of the observation (learnable)."""
    rng = np.random.default_rng(seed)
    w = np.linspace(-1.0, 1.0, OBS).astype(np.float32)

    def seg() -> SegmentBatch:
        obs = rng.standard_normal((n, H, OBS)).astype(np.float32)
        return SegmentBatch(obs, rng.uniform(-1, 1, (n, H, ACT)).astype(np.float32), (obs @ w).astype(np.float32),
                            rng.integers(0, 1000, n), rng.standard_normal((n, H, STATE)))  # fmt: skip

    return PairBatch(seg(), seg())


def answer_as_shown(engine, clock, uid: int, answers: dict[str, str]) -> None:
    """``uid`` claims each pair and presses the side that shows ``answers[pair]`` (learner's order) to them."""
    for _ in answers:
        pair = transact(engine, claim_next, uid, clock(), 300)
        swapped = shown_swapped(SECRET, uid, pair.id)
        pressed = SWAP_CHOICE[answers[pair.id]] if swapped else answers[pair.id]
        transact(engine, submit_label, pair.id, uid, pressed, clock(), None, swapped)


def test_sorting_by_disagreement_puts_planted_wrong_labels_first(engine, run, clock, make_user):  # noqa: F811
    n, planted_n = 200, 10
    pairs = known_reward_pairs(n)
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    ids = teacher.submit(pairs)
    make_ready(engine, ids)
    truth = ScriptedTeacher(TeacherConfig(), seed=0).label(pairs)  # 1.0 left, 0.0 right
    gap = np.abs(pairs.left.true_rewards.sum(1) - pairs.right.true_rewards.sum(1))
    planted = {ids[i] for i in np.argsort(-gap)[: 2 * planted_n : 2]}  # clear pairs, answered the wrong way
    answers = {pid: ("left" if truth[i] == 1.0 else "right") for i, pid in enumerate(ids)}
    answers.update({pid: SWAP_CHOICE[answers[pid]] for pid in planted})
    (uid,) = user_ids(make_user, engine, 1)
    answer_as_shown(engine, clock, uid, answers)
    clock.advance(60)
    delivered = dict(teacher.poll())  # the learner's view: y in its order, swaps mapped back once
    assert {pid for pid in planted if delivered[pid] != truth[ids.index(pid)]} == planted
    y = np.array([delivered[pid] for pid in ids], np.float32)
    model = RewardEnsemble(OBS, ACT, RewardConfig(reward_hidden_dim=32, reward_hidden_depth=2), seed=0)
    train_reward("pebble", model, pairs, y, None, SemiConfig(), np.random.default_rng(0), updates=200)
    SQLSink(engine, run, clock=clock).write_beliefs(Beliefs(ids, *pair_beliefs(model, pairs), fit=1, env_step=500))
    with Session(engine) as s:
        page = review(s, ReviewQuery(run, "disagreement", per_page=planted_n))
    assert page["total"] == n and page["fit"] == 1
    assert {r["pair_id"] for r in page["rows"]} == planted
    dis = [r["disagreement"] for r in page["rows"]]
    assert dis == sorted(dis, reverse=True) and min(dis) > 0.5
    for r in page["rows"]:  # the model's P of the clip the person saw on the left, and what they pressed
        assert r["p_shown_left"] == pytest.approx(1 - r["p_left"] if r["swapped"] else r["p_left"], abs=1e-4)
        assert r["disagreement"] == pytest.approx(abs(r["p_left"] - CHOICE_TO_Y[r["choice"]]), abs=1e-4)


@pytest.fixture
def labeled(engine, run, clock, make_user):  # noqa: F811 - the fixture
    """Run r1: 6 pairs, 2 people answer each (k = 2); beliefs of fit 1 with P = 0.1 ... 0.6; pair 0 gold."""
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    ids = teacher.submit(batch(6))
    make_ready(engine, ids)
    ann = user_ids(make_user, engine, 2)
    for uid in ann:
        answer_as_shown(engine, clock, uid, dict.fromkeys(ids, "left"))
    b = beliefs_for(ids[:5], 1)  # the last pair has no belief yet
    b.p_left[:] = [0.1, 0.2, 0.3, 0.4, 0.5]
    b.p_std[:] = [0.05, 0.01, 0.2, 0.3, 0.0]
    SQLSink(engine, run, clock=clock).write_beliefs(b)
    with Session(engine) as s:
        make_gold(s, s.get(Pair, ids[0]), "left", clock(), "researcher")
        s.commit()
    return teacher, ids, ann


def test_sort_filter_and_pages_on_the_server(engine, run, labeled):  # noqa: F811 - the fixture
    _, ids, ann = labeled
    with Session(engine) as s:
        full = review(s, ReviewQuery(run, "disagreement", per_page=200))
        assert full["total"] == 12  # 6 pairs × 2 answers; the gold copy's answers are not rows
        order = [r["pair_id"] for r in full["rows"]]
        assert order[:10:2] == ids[:5] and order[10:] == [ids[5]] * 2  # |P - 1| falls with P; no belief last
        asc = review(s, ReviewQuery(run, "disagreement", descending=False, per_page=200))
        assert [r["pair_id"] for r in asc["rows"]][:10:2] == ids[:5][::-1] and asc["rows"][-1]["p_left"] is None
        spread = review(s, ReviewQuery(run, "spread", per_page=2))
        assert [r["pair_id"] for r in spread["rows"]] == [ids[3]] * 2 and spread["total"] == 12
        pages = [review(s, ReviewQuery(run, "disagreement", page=p, per_page=5))["rows"] for p in (1, 2, 3)]
        assert [r["label_id"] for pg in pages for r in pg] == [r["label_id"] for r in full["rows"]]
        gold = review(s, ReviewQuery(run, gold="yes", per_page=200))
        assert {r["pair_id"] for r in gold["rows"]} == {ids[0]} and gold["rows"][0]["gold_answer"] == "left"
        assert review(s, ReviewQuery(run, gold="no"))["total"] == 10
        one = review(s, ReviewQuery(run, annotator="ann1", per_page=200))
        assert one["total"] == 6 and {r["annotator"] for r in one["rows"]} == {"ann1"}
        assert review(s, ReviewQuery(run, annotator="oracle"))["total"] == 0
    for bad in ({"sort": "label"}, {"gold": "maybe"}, {"per_page": 0}, {"page": 0}):
        with pytest.raises(ValueError):
            ReviewQuery(run, **bad)


def test_excluding_one_answer_withdraws_it_from_the_learner(engine, run, clock, labeled):  # noqa: F811
    teacher, ids, ann = labeled
    clock.advance(60)  # past the undo window: the answers are final
    assert len(teacher.poll()) == 6  # every pair delivered (k = 2 answers each)
    with Session(engine) as s:
        lid = s.exec(select(Label.id).where(Label.pair_id == ids[2], Label.annotator_id == ann[0])).scalar_one()
        others = s.exec(select(Label.id).where(Label.annotator_id == ann[0], Label.id != lid)).scalars().all()
    out = transact(engine, exclude_label, lid)
    assert out == {"label_id": lid, "pair_id": ids[2], "excluded": True, "pair_reopened": True,
                   "answered_as_skip": False}  # fmt: skip
    assert transact(engine, exclude_label, lid)["pair_reopened"] is False  # twice changes nothing
    assert teacher.withdrawn() == [ids[2]]  # the learner is told, as for an excluded annotator
    with Session(engine) as s:
        assert s.get(Pair, ids[2]).labels_count == 1  # reopened: someone else answers it
        assert not any(s.get(Label, o).excluded for o in others)  # their other answers stand
        row = next(r for r in review(s, ReviewQuery(run, per_page=200))["rows"] if r["label_id"] == lid)
        assert row["excluded"] is True
    with pytest.raises(LookupError):
        transact(engine, exclude_label, 10**6)


def test_an_oracle_answer_is_reviewed_and_excluded_without_reopening(engine, run, clock):  # noqa: F811 - the fixture
    teacher = OracleSQLTeacher(engine, run, "cartpole_swingup", H, ScriptedTeacher(TeacherConfig(), 0), clock=clock)
    ids = teacher.submit(batch(3))
    assert len(teacher.poll()) == 3  # delivered
    SQLSink(engine, run, clock=clock).write_beliefs(beliefs_for(ids, 1))
    with Session(engine) as s:
        page = review(s, ReviewQuery(run, annotator="oracle"))
        row = page["rows"][0]
    assert page["total"] == 3 and {r["source"] for r in page["rows"]} == {"oracle"}
    assert all(r["oracle_pair"] for r in page["rows"])
    out = transact(engine, exclude_label, row["label_id"])
    assert (out["excluded"], out["pair_reopened"], out["answered_as_skip"]) == (True, False, True)
    with Session(engine) as s:
        assert s.get(Pair, row["pair_id"]).labels_wanted == 0  # never asked of people
        again = next(r for r in review(s, ReviewQuery(run))["rows"] if r["label_id"] == row["label_id"])
        assert again["excluded"] is True
    assert teacher.withdrawn() == [row["pair_id"]]  # the learner is told, and gets a skip at the next poll
    assert teacher.poll() == [(row["pair_id"], pytest.approx(float("nan"), nan_ok=True))]


@pytest.mark.slow
def test_ten_thousand_answers_page_through_sorted_on_the_server(tmp_path):
    import time

    from app.bench.research_view import make_review_db
    from app.store.engine import make_engine

    url = f"sqlite:///{tmp_path}/review.db"
    ids = make_review_db(url, 10_000)  # every 37th answer disagrees with the planted P on purpose
    engine = make_engine(url)
    rows, slowest = [], 0.0
    with Session(engine) as s:
        for page in range(1, 51):
            t0 = time.perf_counter()
            got = review(s, ReviewQuery("review", "disagreement", page=page, per_page=200))
            slowest = max(slowest, time.perf_counter() - t0)
            assert got["total"] == 10_000 and got["fit"] == 2
            rows += got["rows"]
    engine.dispose()
    assert len({r["label_id"] for r in rows}) == 10_000
    dis = [r["disagreement"] for r in rows]
    assert dis == sorted(dis, reverse=True)
    wrong = {ids[i] for i in range(0, 10_000, 37)}
    assert {r["pair_id"] for r in rows[: len(wrong)]} == wrong
    assert slowest < 5.0, f"a page took {slowest:.2f} s"
    print(f"slowest of 50 pages of 200 at 10,000 answers: {slowest * 1000:.0f} ms")


def test_the_review_sorts_the_same_on_postgres(pg_url):  # noqa: F811 - the imported fixture
    """The same SQL on a real PostgreSQL server (RELIABILITY 17): beliefs written in bulk, NULLS LAST, paging."""
    from app.bench.research_view import make_review_db
    from app.store.engine import make_engine

    ids = make_review_db(pg_url, 300)
    engine = make_engine(pg_url)
    with Session(engine) as s:
        pages = [review(s, ReviewQuery("review", "disagreement", page=p, per_page=100)) for p in (1, 2, 3)]
        gold = review(s, ReviewQuery("review", gold="yes", annotator="ann0", per_page=100))
    engine.dispose()
    rows = [r for p in pages for r in p["rows"]]
    assert len({r["label_id"] for r in rows}) == 300 and pages[0]["fit"] == 2
    assert {r["pair_id"] for r in rows[:9]} == {ids[i] for i in range(0, 300, 37)}  # the planted wrong ones
    assert {r["pair_id"] for r in gold["rows"]} == {ids[0], ids[100], ids[200]}  # gold copies of every 100th; ann0's
