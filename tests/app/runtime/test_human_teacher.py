"""The SQL teacher: queries become pairs, settled labels come back once, the cursor survives restarts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlmodel import Session

from app.runtime.human_teacher import HumanTeacher, OracleSQLTeacher, SQLTeacher, mean_y
from app.store.datasets import export_lines
from app.store.engine import transact
from app.store.models import Label, Pair, Run
from app.store.queries import claim_next, submit_label, undo_label
from app.store.sql_sink import SQLSink
from learner.teachers import ScriptedTeacher, TeacherConfig
from learner.types import PairBatch, SegmentBatch

OBS, ACT, STATE, H = 5, 1, 4, 10


def batch(n: int, seed: int = 0) -> PairBatch:
    rng = np.random.default_rng(seed)

    def seg() -> SegmentBatch:
        return SegmentBatch(
            obs=rng.standard_normal((n, H, OBS)).astype(np.float32),
            actions=rng.uniform(-1, 1, (n, H, ACT)).astype(np.float32),
            true_rewards=rng.uniform(0, 1, (n, H)).astype(np.float32),
            starts=rng.integers(0, 1000, n),
            states=rng.standard_normal((n, H, STATE)),
        )

    return PairBatch(seg(), seg())


@pytest.fixture
def run(engine):
    with Session(engine) as s:
        s.add(
            Run(
                id="r1", env="cartpole_swingup", method="pebble", teacher="human", status="running", budget=50
            )
        )
        s.commit()
    return "r1"


@pytest.fixture
def teacher(engine, run, clock):
    return HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock, undo_window_s=20)


def make_ready(engine, ids):
    with Session(engine) as s:
        for pid in ids:
            p = s.get(Pair, pid)
            p.render_status, p.left_clip, p.right_clip = "ready", "a.mp4", "b.mp4"
            s.add(p)
        s.commit()


def answer(engine, clock, annotator_id, choice):
    """One annotator claims the next pair and answers it; returns the pair id."""
    pair = transact(engine, claim_next, annotator_id, clock(), 300)
    assert pair is not None
    transact(engine, submit_label, pair.id, annotator_id, choice, clock())
    return pair.id


def user_ids(make_user, engine, n):
    from app.store.models import Annotator

    names = [make_user(f"ann{i}").name for i in range(n)]
    with Session(engine) as s:
        return [s.exec(select(Annotator.id).where(Annotator.name == nm)).scalar_one() for nm in names]


def test_submit_writes_pending_pairs_and_fetch_returns_their_arrays(teacher, engine):
    pairs = batch(3)
    ids = teacher.submit(pairs)
    assert len(set(ids)) == 3
    with Session(engine) as s:
        rows = [s.get(Pair, i) for i in ids]
    assert all(r.render_status == "pending" and r.labels_wanted == 1 and r.run_id == "r1" for r in rows)
    assert rows[0].meta["teacher"] == "human" and rows[0].meta["left_start"] == int(pairs.left.starts[0])
    back = teacher.fetch(list(reversed(ids)))
    np.testing.assert_array_equal(back.left.obs[0], pairs.left.obs[2])
    np.testing.assert_array_equal(back.right.true_rewards[2], pairs.right.true_rewards[0])
    np.testing.assert_array_equal(back.left.states[1], pairs.left.states[1])
    assert back.right.starts[2] == pairs.right.starts[0]
    assert teacher.poll() == []
    with pytest.raises(KeyError):
        teacher.fetch(["nope"])


def test_labels_come_back_once_and_only_after_the_undo_window(teacher, engine, clock, make_user):
    ids = teacher.submit(batch(3))
    make_ready(engine, ids)
    (ann,) = user_ids(make_user, engine, 1)
    first = answer(engine, clock, ann, "left")
    second = answer(engine, clock, ann, "skip")
    assert teacher.poll() == []  # still undoable
    clock.advance(10)
    transact(engine, undo_label, second, ann, clock(), 20, 300)  # taken back ...
    transact(engine, submit_label, second, ann, "right", clock())  # ... and answered again
    clock.advance(12)
    assert teacher.poll() == [(first, 1.0)]  # the re-answer is 12 s old: not yet
    clock.advance(10)
    assert teacher.poll() == [(second, 0.0)]
    assert teacher.poll() == []
    third = answer(engine, clock, ann, "equal")
    clock.advance(30)
    assert teacher.poll() == [(third, 0.5)]


def test_an_unsettled_label_holds_the_cursor_so_nothing_is_skipped(teacher, engine, clock, make_user):
    ids = teacher.submit(batch(2))
    make_ready(engine, ids)
    a, b = user_ids(make_user, engine, 2)
    late = clock()
    clock.advance(30)
    p1 = answer(engine, clock, a, "left")  # lower id, created "now"
    with Session(engine) as s:  # a second label committed with an older timestamp (clock skew)
        pair = s.exec(select(Pair).where(Pair.id != p1)).scalars().first()
        s.add(Label(pair_id=pair.id, annotator_id=b, choice="right", created_at=late))
        pair.labels_count = 1
        s.add(pair)
        other = pair.id
        s.commit()
    assert teacher.poll() == []  # the old-stamped label is settled, but the one before it is not
    clock.advance(25)
    assert sorted(teacher.poll()) == sorted([(p1, 1.0), (other, 0.0)])


def test_redundancy_k_waits_for_k_labels_and_averages(engine, run, clock, make_user):
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    ids = teacher.submit(batch(2))
    make_ready(engine, ids)
    a, b = user_ids(make_user, engine, 2)
    pa = answer(engine, clock, a, "left")
    clock.advance(30)
    assert teacher.poll() == []  # one of two
    state = json.loads(json.dumps(teacher.state_dict()))  # JSON-able, partial answers included
    pb = answer(engine, clock, b, "right")
    assert pb == pa  # b gets the pair a answered first (oldest first)
    clock.advance(30)
    assert teacher.poll() == [(pa, 0.5)]
    resumed = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    resumed.load_state_dict(state)
    assert resumed.poll() == [(pa, 0.5)]  # a learner resumed from before gets it exactly once
    assert math.isnan(mean_y(["skip", "skip"])) and mean_y(["skip", "left"]) == 1.0


def test_state_dict_makes_a_resumed_teacher_see_each_label_once(teacher, engine, run, clock, make_user):
    ids = teacher.submit(batch(4))
    make_ready(engine, ids)
    (ann,) = user_ids(make_user, engine, 1)
    p0 = answer(engine, clock, ann, "left")
    clock.advance(30)
    assert teacher.poll() == [(p0, 1.0)]
    checkpoint = teacher.state_dict()
    p1 = answer(engine, clock, ann, "right")
    clock.advance(30)
    assert teacher.poll() == [(p1, 0.0)]  # consumed by a learner that then crashed
    resumed = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    resumed.load_state_dict(checkpoint)
    assert resumed.poll() == [(p1, 0.0)]
    assert resumed.poll() == []


def test_resubmitting_the_same_queries_after_a_crash_makes_no_duplicate(
    teacher, engine, run, clock, make_user
):
    pairs = batch(2, seed=5)
    checkpoint = teacher.state_dict()
    ids = teacher.submit(pairs)
    make_ready(engine, ids)
    (ann,) = user_ids(make_user, engine, 1)
    answered = answer(engine, clock, ann, "left")
    clock.advance(30)
    assert teacher.poll() == [(answered, 1.0)]
    resumed = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)  # restored RNG: same queries
    resumed.load_state_dict(checkpoint)
    assert resumed.submit(pairs) == ids
    with Session(engine) as s:
        assert len(s.exec(select(Pair.id)).all()) == 2
    assert resumed.poll() == [(answered, 1.0)]
    again = resumed.submit(pairs.take(np.array([ids.index(answered)])))  # asked again after its answer
    assert again != [answered]


def test_mixed_mode_audit_labels_are_never_fed_to_the_learner(engine, run, clock, make_user):
    with Session(engine) as s:
        r = s.get(Run, run)
        r.teacher, r.audit_fraction = "mixed", 1.0
        s.add(r)
        s.commit()
    oracle = ScriptedTeacher(TeacherConfig(), seed=0)
    teacher = HumanTeacher(
        engine, run, "cartpole_swingup", H, clock=clock, oracle=oracle, oracle_spec="scripted"
    )
    ids = teacher.submit(batch(2))
    with Session(engine) as s:
        audits = s.exec(select(Label).where(Label.source == "oracle")).scalars().all()
        assert len(audits) == 2 and {a.oracle_spec for a in audits} == {"scripted"}
        assert all(s.get(Pair, i).render_status == "pending" for i in ids)
    clock.advance(60)
    assert teacher.poll() == []  # audits only
    make_ready(engine, ids)
    (ann,) = user_ids(make_user, engine, 1)
    p = answer(engine, clock, ann, "right")
    clock.advance(30)
    assert teacher.poll() == [(p, 0.0)]


def test_oracle_runs_record_pairs_and_labels_like_human_runs(engine, clock, make_user):
    with Session(engine) as s:
        s.add(Run(id="o1", env="cartpole_swingup", method="pebble", teacher="oracle", status="running"))
        s.add(Run(id="h1", env="cartpole_swingup", method="pebble", teacher="human", status="running"))
        s.commit()
    pairs = batch(3, seed=2)
    oracle = OracleSQLTeacher(
        engine,
        "o1",
        "cartpole_swingup",
        H,
        ScriptedTeacher(TeacherConfig(), seed=0),
        oracle_spec="scripted(oracle)",
        clock=clock,
    )
    oids = oracle.submit(pairs)
    expected = ScriptedTeacher(TeacherConfig(), seed=0).label(pairs)
    assert oracle.poll() == list(zip(oids, expected.tolist(), strict=True))  # at once, no undo wait
    (ann,) = user_ids(make_user, engine, 1)
    assert transact(engine, claim_next, ann, clock(), 300) is None  # never shown to people
    human = HumanTeacher(engine, "h1", "cartpole_swingup", H, clock=clock)
    hids = human.submit(pairs)
    make_ready(engine, hids)
    for _ in hids:
        answer(engine, clock, ann, "left")
    with Session(engine) as s:
        o_lines = [json.loads(x) for x in export_lines(s, "o1")]
        h_lines = [json.loads(x) for x in export_lines(s, "h1")]
    assert len(o_lines) == len(h_lines) == 3
    assert {x["source"] for x in o_lines} == {"oracle"} and {x["annotator"] for x in o_lines} == {
        "scripted(oracle)"
    }
    optional = {"response_ms", "swapped"}  # only a person has a response time and a side order
    assert {frozenset(x) - optional for x in o_lines} == {frozenset(x) - optional for x in h_lines}
    assert sorted(x["left"]["observations"] for x in o_lines) == sorted(
        x["left"]["observations"] for x in h_lines
    )


def test_run_teacher_switch_applies_to_the_next_submit(engine, run, clock):
    teacher = SQLTeacher(
        engine, run, "cartpole_swingup", H, clock=clock, oracle=ScriptedTeacher(TeacherConfig(), seed=0)
    )
    first = teacher.submit(batch(1, seed=1))
    with Session(engine) as s:
        r = s.get(Run, run)
        r.teacher = "oracle"
        s.add(r)
        s.commit()
    second = teacher.submit(batch(1, seed=2))
    with Session(engine) as s:
        assert s.get(Pair, first[0]).meta["teacher"] == "human"
        assert s.get(Pair, second[0]).meta["teacher"] == "oracle"
    assert [q for q, _ in teacher.poll()] == second


def test_sql_sink_writes_metrics_rounds_and_waiting(engine, run):
    sink = SQLSink(engine, run)
    sink.write({"event": "waiting", "env_step": 300, "outstanding": 4})
    sink.write(
        {
            "event": "episode",
            "env_step": 1000,
            "episode_return": 12.5,
            "success": 0.0,
            "labels_used": 0,
            "reward_accuracy": None,
        }
    )
    sink.write(
        {
            "event": "feedback",
            "env_step": 1200,
            "labels_used": 4,
            "reward_accuracy": 0.75,
            "loss": 0.3,
            "pseudo_labels": 7,
            "pseudo_label_accuracy": 6 / 7,
            "pseudo_label_candidates": 40,
            "confidence_hist": [1, 2, 37],
            "confidence_bins": [0.5, 0.7, 0.9, 1.0],
        }
    )
    sink.write({"event": "waiting", "env_step": 1300, "outstanding": 0})
    from app.store.models import Metric, PseudoLabelRound

    with Session(engine) as s:
        r = s.get(Run, run)
        assert (r.env_steps, r.labels_used, r.waiting_labels) == (1300, 4, 0)
        ms = s.exec(select(Metric).order_by(Metric.id)).scalars().all()
        assert [(m.env_step, m.reward_accuracy) for m in ms] == [(1000, None), (1200, 0.75)]
        (rd,) = s.exec(select(PseudoLabelRound)).scalars().all()
        assert (rd.round, rd.n_candidates, rd.n_passed) == (1, 40, 7)
        assert rd.accuracy == pytest.approx(6 / 7) and (rd.env_step, rd.labels_used) == (1200, 4)
        assert rd.histogram == {"edges": [0.5, 0.7, 0.9, 1.0], "counts": [1, 2, 37]}


def test_a_pair_that_cannot_be_rendered_comes_back_once_as_a_skip(teacher, engine, run):
    (pid,) = teacher.submit(batch(1, seed=9))
    with Session(engine) as s:
        p = s.get(Pair, pid)
        p.render_status = "failed"
        s.add(p)
        s.commit()
    ((got, y),) = teacher.poll()
    assert got == pid and math.isnan(y)
    assert teacher.poll() == []
    resumed = HumanTeacher(engine, run, "cartpole_swingup", H)
    resumed.load_state_dict(json.loads(json.dumps(teacher.state_dict())))
    assert resumed.poll() == []


def test_unanswered_counts_pairs_people_still_owe_and_is_none_in_oracle_mode(engine, run, clock, make_user):
    oracle = ScriptedTeacher(TeacherConfig(), seed=0)
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock, oracle=oracle)  # follows Run.teacher
    ids = teacher.submit(batch(3))
    make_ready(engine, ids)
    assert teacher.unanswered() == 3
    (ann,) = user_ids(make_user, engine, 1)
    answer(engine, clock, ann, "left")  # counted at once: the undo window delays the learner, not this
    assert teacher.unanswered() == 2
    with Session(engine) as s:
        s.get(Run, run).teacher = "oracle"
        s.commit()
    assert teacher.unanswered() is None  # an oracle answers at submit: never ask early for it


def test_heartbeat_schedule_reaches_the_run_row(engine, run):
    sink = SQLSink(engine, run)
    sink.progress(1200, 10, 4, (1400, 18.5))
    with Session(engine) as s:
        r = s.get(Run, run)
        assert (r.env_steps, r.labels_used, r.waiting_labels, r.next_ask_step, r.steps_per_s) == \
            (1200, 10, 4, 1400, 18.5)
    sink.progress(1300, 10, 0, (None, float("nan")))  # budget spent, pace unknown
    with Session(engine) as s:
        r = s.get(Run, run)
        assert (r.next_ask_step, r.steps_per_s) == (None, None)


def test_sql_sink_keeps_evaluations_apart_from_training_episodes(engine, run):
    """Issue 24: the live run records the learner's deterministic evaluations; the dashboard plots those."""
    from app.store.models import Metric
    from app.store.runs import metrics_after

    sink = SQLSink(engine, run)
    sink.write({"event": "episode", "env_step": 1000, "episode_return": 12.5, "success": 0.0, "labels_used": 0})
    sink.write({"event": "eval", "env_step": 1000, "labels_used": 0, "return": 80.25, "return_std": 3.0,
                "episodes": 10, "success": 0.4})  # fmt: skip
    with Session(engine) as s:
        points = metrics_after(s, run)
        assert [(p["kind"], p["episode_return"], p["success"]) for p in points] == [
            ("train", 12.5, 0.0), ("eval", 80.25, 0.4)]
        assert s.exec(select(func.count()).select_from(Metric)).scalar_one() == 2
