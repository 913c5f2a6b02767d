"""app/store/pseudo.py and research_clips.py on a real SQLite file: a fit's pseudo-label sample as pairs to render
(never to serve), the newest fits kept, the page's view; an oracle pair's clips on request."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlmodel import Session

from app.runtime.human_teacher import HumanTeacher, OracleSQLTeacher
from app.store.engine import transact
from app.store.gold import ensure_gold, make_gold
from app.store.models import Pair, PseudoSample, Run
from app.store.payload import decode_payload, encode_payload
from app.store.pseudo import KEEP_SAMPLE_FITS, PSEUDO, pseudo_fits, pseudo_view, write_pseudo_labels
from app.store.queries import claim_next
from app.store.research_clips import request_render
from app.store.sql_sink import SQLSink
from learner.metrics import PseudoLabels
from learner.teachers import ScriptedTeacher, TeacherConfig
from tests.app.runtime.test_human_teacher import H, batch, make_ready, run, user_ids  # noqa: F401

#: Teacher's P and the simulator's y of the 4 sampled pairs: wrong, right, a tie, right.
P_TEACHER = np.array([0.97, 0.08, 0.9, 0.95], np.float32)
TRUTH = np.array([0.0, 0.0, np.nan, 1.0], np.float32)


def sample_for(fit: int, n: int = 4, seed: int = 0) -> PseudoLabels:
    rng = np.random.default_rng(seed)
    p = P_TEACHER[:n]
    return PseudoLabels(batch(n, seed), p, np.maximum(p, 1 - p), np.full(n, 0.7, np.float32),
                        np.full(n, 0.05, np.float32), rng.uniform(-1, 1, (n, 2, H)).astype(np.float32),
                        rng.uniform(0, 0.2, (n, 2, H)).astype(np.float32), TRUTH[:n], kept=40 + fit,
                        candidates=100, round=1, fit=fit, env_step=1000 * fit)  # fmt: skip


def pseudo_pairs(engine, run_id="r1") -> list[Pair]:
    with Session(engine) as s:
        return list(s.exec(select(Pair).where(Pair.run_id == run_id).order_by(Pair.created_at)).scalars())


def test_a_sample_becomes_pairs_to_render_that_no_queue_serves(engine, run, clock, make_user):  # noqa: F811
    SQLSink(engine, run, clock=clock).write_pseudo_labels(sample_for(fit=1))
    pairs = pseudo_pairs(engine)
    assert len(pairs) == 4 and all(p.render_status == "pending" and p.labels_wanted == 0 for p in pairs)
    assert all(p.meta["teacher"] == PSEUDO and p.meta["fit"] == 1 and p.env == "cartpole_swingup" for p in pairs)
    s1 = sample_for(fit=1)
    arrays = decode_payload(pairs[0].payload)  # the states the render worker replays, in the learner's order
    np.testing.assert_array_equal(arrays["left_states"], s1.pairs.left.states[0])
    np.testing.assert_array_equal(arrays["right_true_rewards"], s1.pairs.right.true_rewards[0])
    make_ready(engine, [p.id for p in pairs])  # rendered: still nobody's to label
    (uid,) = user_ids(make_user, engine, 1)
    assert transact(engine, claim_next, uid, clock(), 300) is None
    with Session(engine) as s:
        assert ensure_gold(s, s.get(Run, run), 3, clock()) == 0  # automatic gold never picks one
        with pytest.raises(ValueError, match="never shown to annotators"):
            make_gold(s, s.get(Pair, pairs[0].id), "left", clock(), "researcher")
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    assert teacher.outstanding() == 0 and teacher.poll() == []
    with Session(engine) as s:  # clips that failed are not the learner's business either
        for p in s.exec(select(Pair)).scalars():
            p.render_status = "failed"
            s.add(p)
        s.commit()
    assert teacher.poll() == []


def test_the_view_puts_the_teachers_wrong_answers_first(engine, run, clock):  # noqa: F811
    SQLSink(engine, run, clock=clock).write_pseudo_labels(sample_for(fit=3))
    with Session(engine) as s:
        view = pseudo_view(s, run)
    assert (view["fit"], view["env_step"], view["round"], view["kept"], view["candidates"]) == (3, 3000, 1, 43, 100)
    assert (view["disagree"], view["agree"], view["ties"], view["rendered"]) == (1, 2, 1, 0)
    rows = view["pairs"]
    assert [r["agrees"] for r in rows] == [False, None, True, True]  # wrong, tie, then right by confidence
    wrong = rows[0]
    assert (wrong["teacher_choice"], wrong["truth"], wrong["p_teacher"], wrong["confidence"]) == ("left", "right",
                                                                                                  0.97, 0.97)
    assert [r["confidence"] for r in rows[2:]] == [0.95, 0.92]
    assert wrong["p_student"] == 0.7 and wrong["belief"]["p_left"] == 0.7 and len(wrong["belief"]["left_mean"]) == H
    assert len(wrong["true_reward"]["left"]) == H and wrong["render_status"] == "pending"
    with Session(engine) as s:
        assert pseudo_view(s, "nobody") == {"fit": None, "env_step": None, "round": None, "kept": 0, "candidates": 0,
                                            "agree": 0, "disagree": 0, "ties": 0, "rendered": 0, "pairs": []}


def test_the_newest_fits_are_kept_and_a_restart_replaces_newer_ones(engine, run, clock):  # noqa: F811
    sink = SQLSink(engine, run, clock=clock)
    for fit in range(1, 8):
        sink.write_pseudo_labels(sample_for(fit, seed=fit))
    assert KEEP_SAMPLE_FITS == 5
    with Session(engine) as s:
        fits = sorted(s.exec(select(PseudoSample.fit).distinct()).scalars())
        assert fits == [3, 4, 5, 6, 7] and s.exec(select(func.count()).select_from(Pair)).scalar_one() == 20  # gone
    sink.write_pseudo_labels(sample_for(5, n=2, seed=9))  # a learner resumed from fit 4 fits again
    with Session(engine) as s:
        assert sorted(s.exec(select(PseudoSample.fit)).scalars()) == [3] * 4 + [4] * 4 + [5, 5]
        assert pseudo_view(s, run)["fit"] == 5
        assert s.exec(select(func.count()).select_from(Pair)).scalar_one() == 10
    with Session(engine) as s:
        assert pseudo_view(s, run, fit=6)["pairs"] == []


def test_the_kept_fits_are_listed_newest_first_and_each_can_be_viewed(engine, run, clock):  # noqa: F811
    sink = SQLSink(engine, run, clock=clock)
    for fit in range(1, 8):
        sink.write_pseudo_labels(sample_for(fit, n=4 if fit % 2 else 3, seed=fit))
    with Session(engine) as s:
        fits = pseudo_fits(s, run)
        # fits 3-7 kept; the teacher is wrong on the first pair of each (P 0.97 left, the simulator prefers right)
        assert fits == [{"fit": f, "env_step": 1000 * f, "pairs": 4 if f % 2 else 3, "disagree": 1}
                        for f in (7, 6, 5, 4, 3)]  # fmt: skip
        for f in fits:
            view = pseudo_view(s, run, f["fit"])
            assert (view["fit"], view["env_step"], len(view["pairs"]), view["disagree"], view["kept"]) == \
                (f["fit"], f["env_step"], f["pairs"], f["disagree"], 40 + f["fit"])
            assert all(r["belief"]["fit"] == f["fit"] for r in view["pairs"])  # that fit's student, not the newest's
        assert pseudo_fits(s, "nobody") == []


def test_an_oracle_pair_is_rendered_when_a_researcher_asks(engine, run, clock):  # noqa: F811
    oracle = OracleSQLTeacher(engine, run, "cartpole_swingup", H, ScriptedTeacher(TeacherConfig(), 0), clock=clock)
    (oid,) = oracle.submit(batch(1, seed=5))
    (hid,) = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock).submit(batch(1, seed=6))
    assert transact(engine, request_render, oid) == {"pair_id": oid, "render_status": "pending"}
    with Session(engine) as s:
        assert s.get(Pair, oid).render_status == "pending" and s.get(Pair, oid).labels_wanted == 0
    assert transact(engine, request_render, oid)["render_status"] == "pending"  # asked twice: nothing more
    assert transact(engine, request_render, hid)["render_status"] == "pending"  # a person's, in its queue
    with Session(engine) as s:
        s.get(Pair, hid).render_status = "failed"
        s.commit()
    with pytest.raises(ValueError, match="labeling queue"):
        transact(engine, request_render, hid)  # a person's pair that failed: the learner got a skip for it
    with pytest.raises(LookupError):
        transact(engine, request_render, "nope")
    arrays = decode_payload(pseudo_pairs(engine)[0].payload)
    arrays["left_states"] = np.zeros((H, 0))
    with Session(engine) as s:
        s.add(Pair(id="imported", run_id=run, env="cartpole_swingup", segment_length=H, render_status="imported",
                   labels_wanted=0, payload=encode_payload(arrays)))  # fmt: skip
        s.commit()
    with pytest.raises(ValueError, match="no physics states"):
        transact(engine, request_render, "imported")


def test_an_unknown_run_stores_nothing(engine, clock):
    with Session(engine) as s:
        assert write_pseudo_labels(s, "nobody", sample_for(1), [b""] * 4, clock()) == 0
        assert s.exec(select(func.count()).select_from(PseudoSample)).scalar_one() == 0
