"""RELIABILITY 30 through the SQL teacher: excluded labels are withdrawn from the learner once, and gold
pairs never reach it (app/runtime/withdrawals.py, app/store/gold.py)."""

from __future__ import annotations

from sqlmodel import Session

from app.runtime.human_teacher import HumanTeacher
from app.store.engine import transact
from app.store.models import Pair
from app.store.queries import submit_label
from tests.app.runtime.test_human_teacher import H, answer, batch, make_ready, run, user_ids  # noqa: F401


def test_30_excluding_an_annotator_withdraws_delivered_answers_once_and_reopens_the_pairs(
    engine, run, clock, make_user  # noqa: F811 - the fixture
):
    from app.store.users import set_excluded

    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    ids = teacher.submit(batch(3))
    make_ready(engine, ids)
    bad, good, third = user_ids(make_user, engine, 3)
    for who in (bad, good):
        for _ in range(2):
            answer(engine, clock, who, "left")  # pairs 0 and 1 get two answers each
    answer(engine, clock, bad, "right")  # pair 2: one answer, not delivered (k = 2)
    clock.advance(30)
    delivered = dict(teacher.poll())
    assert set(delivered) == set(ids[:2])
    result = transact(engine, set_excluded, "ann0", True)
    assert (result["labels_flagged"], result["pairs_reopened"]) == (3, 3)
    assert sorted(teacher.withdrawn()) == sorted(ids[:2])  # delivered: the learner is told
    assert teacher.withdrawn() == []  # once
    assert teacher.partial[ids[2]] == []  # not delivered: the excluded answer simply no longer counts
    # Someone else answers what reopened; each pair comes back with the answers that still stand.
    for _ in range(3):
        answer(engine, clock, third, "right")
    clock.advance(30)
    again = dict(teacher.poll())
    assert again == {ids[0]: 0.5, ids[1]: 0.5}  # good's "left" + third's "right"; pair 2 still needs one
    state = teacher.state_dict()
    resumed = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    resumed.load_state_dict(state)
    assert resumed.withdrawn() == []  # a resumed learner is not told twice


def test_30_gold_answers_never_reach_the_learner(engine, run, clock, make_user):  # noqa: F811 - the fixture
    from app.store.gold import make_gold

    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    ids = teacher.submit(batch(2))
    make_ready(engine, ids)
    with Session(engine) as s:
        g = make_gold(s, s.get(Pair, ids[0]), "left", clock(), "researcher").id
        s.commit()
    (ann,) = user_ids(make_user, engine, 1)
    from app.store.gold import serve_gold

    assert transact(engine, serve_gold, ann, run, clock(), 300).id == g
    transact(engine, submit_label, g, ann, "left", clock())
    answer(engine, clock, ann, "right")  # an ordinary pair (the other one: I saw ids[0] as gold)
    clock.advance(30)
    assert teacher.poll() == [(ids[1], 0.0)]
    assert teacher.unanswered() == 1  # ids[0] still waits for someone; the gold copy is owed by nobody


# ----- an oracle's answer a researcher excludes (app/store/users.exclude_label): a skip, never asked again -----

ORACLE_TINY = ["poll_every=10", "steps=400", "budget=20"]  # sessions at 200 and 350, 10 oracle answers each


def oracle_learner(engine, run_id, clock, checkpoint_dir=None):
    """A real tiny Learner (cartpole) whose teacher is the app's oracle teacher on the test's SQLite file."""
    from app.runtime.human_teacher import OracleSQLTeacher
    from learner.loop import Learner
    from learner.metrics import ListSink
    from learner.teachers import ScriptedTeacher, TeacherConfig
    from tests.learner.test_loop import tiny

    cfg = tiny(*ORACLE_TINY)
    teacher = OracleSQLTeacher(engine, run_id, "cartpole_swingup", cfg.loop.segment_length,
                               ScriptedTeacher(TeacherConfig(), 0), clock=clock)  # fmt: skip
    return cfg, Learner(cfg, teacher=teacher, sink=ListSink(), checkpoint_dir=checkpoint_dir)


def oracle_label_of(engine, pair_id: str) -> int:
    from sqlalchemy import select

    from app.store.models import Label

    with Session(engine) as s:
        return s.exec(select(Label.id).where(Label.pair_id == pair_id, Label.source == "oracle")).scalar_one()


def test_30_an_excluded_oracle_answer_is_dropped_by_the_learner_for_good(engine, run, clock):  # noqa: F811
    import math

    from app.store.users import exclude_label

    _, learner = oracle_learner(engine, run, clock)
    learner.run(230)  # session 1 asked and answered at 200, fitted
    assert learner.labels_used == 10 and not learner.pending and not any(map(math.isnan, learner.labels))
    wrong = learner.labeled_ids[3]
    out = transact(engine, exclude_label, oracle_label_of(engine, wrong))
    assert out["excluded"] is True and out["pair_reopened"] is False and out["answered_as_skip"] is True
    learner.run(260)  # the poll at 230: withdrawn, then answered as a skip at once
    assert learner.labels_withdrawn == 1 and not learner.pending and learner.labels_used == 10
    y = dict(zip(learner.labeled_ids, learner.labels, strict=True))
    assert math.isnan(y[wrong]) and sum(map(math.isnan, learner.labels)) == 1
    events = [r for r in learner.sink.records if r["event"] == "withdrawn"]
    assert events == [{"event": "withdrawn", "env_step": 230, "withdrawn": 1, "labels_withdrawn": 1,
                       "labels_used": 9, "outstanding": 1}]  # fmt: skip
    learner.run()  # to the end: session 2, its fit; the pair is never asked again nor withdrawn twice
    assert learner.labels_used == 20 and learner.labels_withdrawn == 1 and not learner.pending
    assert math.isnan(dict(zip(learner.labeled_ids, learner.labels, strict=True))[wrong])
    fits = [r for r in learner.sink.records if r["event"] == "feedback"]
    assert len(fits) >= 2 and fits[-1]["labels_withdrawn"] == 1  # the later fit says so
    with Session(engine) as s:
        from sqlalchemy import func, select

        assert s.exec(select(func.count()).select_from(Pair).where(Pair.run_id == run)).scalar_one() == 20
    assert transact(engine, exclude_label, oracle_label_of(engine, wrong))["excluded"] is True  # again: nothing
    assert learner.teacher.withdrawn() == [] and learner.teacher.poll() == []


def test_30_a_crash_between_withdrawal_and_poll_still_ends_in_the_skip(engine, run, clock, tmp_path):  # noqa: F811
    import math

    from app.store.users import exclude_label
    from learner.loop import Learner
    from learner.person import take_back_withdrawn

    cfg, learner = oracle_learner(engine, run, clock, checkpoint_dir=tmp_path)
    learner.run(230)
    wrong = learner.labeled_ids[0]
    transact(engine, exclude_label, oracle_label_of(engine, wrong))
    take_back_withdrawn(learner)  # withdrawn; the learner dies before its next poll
    assert wrong in learner.pending and learner.teacher.skips_owed == [wrong]
    learner.save_checkpoint()
    _, fresh = oracle_learner(engine, run, clock)
    resumed = Learner.resume(cfg, tmp_path, teacher=fresh.teacher, sink=fresh.sink)
    assert wrong in resumed.pending and resumed.teacher.skips_owed == [wrong] and resumed.labels_withdrawn == 1
    resumed.run(260)
    assert not resumed.pending and math.isnan(dict(zip(resumed.labeled_ids, resumed.labels, strict=True))[wrong])
    assert resumed.labels_withdrawn == 1 and resumed.labels_used == 10 and resumed.teacher.skips_owed == []


def test_30_oracle_exclusion_round_trips_the_state_dict_and_before_delivery_is_a_skip(engine, run, clock):  # noqa: F811
    import json
    import math

    from app.runtime.human_teacher import OracleSQLTeacher
    from app.store.users import exclude_label
    from learner.teachers import ScriptedTeacher, TeacherConfig

    def oracle_teacher():
        return OracleSQLTeacher(engine, run, "cartpole_swingup", H, ScriptedTeacher(TeacherConfig(), 0), clock=clock)

    teacher = oracle_teacher()
    ids = teacher.submit(batch(3))
    transact(engine, exclude_label, oracle_label_of(engine, ids[0]))  # excluded before the learner polled
    got = dict(teacher.poll())
    assert set(got) == set(ids) and math.isnan(got[ids[0]]) and not math.isnan(got[ids[1]])
    assert teacher.withdrawn() == []  # delivered as a skip already: nothing to take back
    transact(engine, exclude_label, oracle_label_of(engine, ids[2]))  # after delivery
    assert teacher.withdrawn() == [ids[2]] and teacher.withdrawn() == []
    state = json.loads(json.dumps(teacher.state_dict()))  # the checkpoint's JSON
    assert state["skips_owed"] == [ids[2]]
    resumed = oracle_teacher()
    resumed.load_state_dict(state)
    assert resumed.withdrawn() == []  # not told twice
    (pid, y), = resumed.poll()
    assert pid == ids[2] and math.isnan(y) and resumed.poll() == [] and resumed.skips_owed == []
    assert teacher.state_dict()["skips_owed"] == [ids[2]]  # the original still owes it (it never polled)
