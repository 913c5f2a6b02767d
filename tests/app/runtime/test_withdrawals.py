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
