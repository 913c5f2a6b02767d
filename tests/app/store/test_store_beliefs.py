"""app/store/beliefs.py on a real SQLite file: one fit's beliefs per pair, the newest fits kept, the pair view."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select
from sqlmodel import Session

from app.runtime.human_teacher import HumanTeacher
from app.store.beliefs import (
    KEEP_FITS,
    belief_of,
    decode_strips,
    encode_strips,
    latest_fit,
    pair_view,
    write_beliefs,
)
from app.store.engine import transact
from app.store.gold import make_gold
from app.store.models import Annotator, Pair, PairBelief
from app.store.queries import claim_next, shown_swapped, submit_label
from app.store.sql_sink import SQLSink
from learner.metrics import Beliefs
from tests.app.runtime.test_human_teacher import H, batch, make_ready, run, user_ids  # noqa: F401


def beliefs_for(ids: list[str], fit: int, p: float = 0.8, seed: int = 0) -> Beliefs:
    """Beliefs with P = ``p`` for every pair and strips from ``seed``."""
    rng = np.random.default_rng(seed)
    n = len(ids)
    return Beliefs(list(ids), rng.uniform(-1, 1, (n, 2, H)).astype(np.float32),
                   rng.uniform(0, 0.2, (n, 2, H)).astype(np.float32), np.full(n, p, np.float32),
                   np.full(n, 0.05, np.float32), fit=fit, env_step=1000 * fit)  # fmt: skip


def rows_of(engine, run_id="r1") -> list[tuple[str, int]]:
    with Session(engine) as s:
        return sorted(s.exec(select(PairBelief.pair_id, PairBelief.fit).where(PairBelief.run_id == run_id)).all())


def test_strips_round_trip_as_float16():
    rng = np.random.default_rng(1)
    mean, std = rng.uniform(-1, 1, (2, 50)), rng.uniform(0, 0.3, (2, 50))
    blob = encode_strips(mean, std)
    assert len(blob) == 4 * 50 * 2  # 400 bytes a pair at H = 50
    back = decode_strips(blob, 50)
    np.testing.assert_allclose(back["left_mean"], mean[0], atol=1e-3)
    np.testing.assert_allclose(back["right_std"], std[1], atol=1e-3)


def test_a_fit_is_stored_per_pair_and_the_newest_fits_are_kept(engine, run, clock):  # noqa: F811 - fixture
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    ids = teacher.submit(batch(4))
    sink = SQLSink(engine, run, clock=clock)
    for fit in (1, 2, 3, 4):
        sink.write_beliefs(beliefs_for(ids[: fit], fit, seed=fit))  # more pairs each fit
    assert KEEP_FITS == 2
    assert rows_of(engine) == sorted([(p, 3) for p in ids[:3]] + [(p, 4) for p in ids])
    with Session(engine) as s:
        assert latest_fit(s, run) == 4
        b = belief_of(s, ids[0])
        assert (b.fit, b.env_step, b.steps) == (4, 4000, H) and b.p_left == pytest.approx(0.8)
        want = beliefs_for(ids, 4, seed=4)
        np.testing.assert_allclose(decode_strips(b.strips, H)["right_mean"], want.reward_mean[0, 1], atol=2e-3)


def test_a_learner_that_started_over_replaces_the_newer_fits(engine, run, clock):  # noqa: F811 - fixture
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    ids = teacher.submit(batch(3))
    sink = SQLSink(engine, run, clock=clock)
    for fit in (5, 6):
        sink.write_beliefs(beliefs_for(ids, fit))
    sink.write_beliefs(beliefs_for(ids[:1], 1, p=0.1))  # its checkpoint was lost: fit 1 again
    assert rows_of(engine) == [(ids[0], 1)]
    with Session(engine) as s:
        assert belief_of(s, ids[0]).p_left == pytest.approx(0.1)


def test_ids_that_are_not_the_runs_pairs_are_skipped(engine, run, clock):  # noqa: F811 - fixture
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    ids = teacher.submit(batch(2))
    n = transact(engine, write_beliefs, run, beliefs_for([ids[0], "someone-elses", ids[1]], 1), clock())
    assert n == 2 and rows_of(engine) == sorted([(ids[0], 1), (ids[1], 1)])


def test_the_pair_view_maps_each_answer_to_what_its_person_saw(engine, run, clock, make_user):  # noqa: F811
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, labels_wanted=2, clock=clock)
    pairs = batch(1, seed=4)
    (pid,) = teacher.submit(pairs)
    make_ready(engine, [pid])
    uids = user_ids(make_user, engine, 6)
    swaps = {u: shown_swapped("k", u, pid) for u in uids}
    plain, swapped = next(u for u in uids if not swaps[u]), next(u for u in uids if swaps[u])
    for uid in (plain, swapped):  # both press the clip they saw on the left
        assert transact(engine, claim_next, uid, clock(), 300).id == pid
        transact(engine, submit_label, pid, uid, "left", clock(), None, swaps[uid])
    SQLSink(engine, run, clock=clock).write_beliefs(beliefs_for([pid], 2, p=0.9))
    with Session(engine) as s:
        names = dict(s.exec(select(Annotator.id, Annotator.name)).all())
        view = pair_view(s, pid, names)
        assert pair_view(s, "nope", names) is None
    assert view["belief"]["fit"] == 2 and view["belief"]["p_left"] == pytest.approx(0.9)
    assert len(view["belief"]["left_mean"]) == H
    np.testing.assert_allclose(view["true_reward"]["left"], pairs.left.true_rewards[0], atol=1e-4)
    by = {lab["annotator"]: lab for lab in view["labels"]}
    a, b = by[names[plain]], by[names[swapped]]
    assert (a["swapped"], a["pressed"], a["choice"], a["p_shown_left"]) == (False, "left", "left", pytest.approx(0.9))
    assert (b["swapped"], b["pressed"], b["choice"], b["p_shown_left"]) == (True, "left", "right", pytest.approx(0.1))


def test_a_gold_copy_shows_the_belief_about_its_original(engine, run, clock):  # noqa: F811 - fixture
    teacher = HumanTeacher(engine, run, "cartpole_swingup", H, clock=clock)
    (pid,) = teacher.submit(batch(1))
    make_ready(engine, [pid])
    SQLSink(engine, run, clock=clock).write_beliefs(beliefs_for([pid], 1, p=0.3))
    with Session(engine) as s:
        gold = make_gold(s, s.get(Pair, pid), "right", clock(), "researcher").id
        s.commit()
        assert belief_of(s, gold).pair_id == pid
        assert pair_view(s, pid, {})["gold_answer"] == "right"


def test_a_database_from_before_beliefs_is_migrated_with_its_labels(tmp_path):
    """Schema version 2 (no pair_beliefs, no ix_pairs_run_gold_id) comes up to date; labels stay."""
    import sqlite3

    from app.store.engine import make_engine
    from app.store.migrations import current_version, latest_version, migrate

    path = tmp_path / "v2.sqlite"
    engine = make_engine(f"sqlite:///{path}")
    migrate(engine)
    engine.dispose()
    con = sqlite3.connect(path)
    con.executescript("""
        INSERT INTO runs (id, env, method, teacher, status, budget, labels_used, labels_withdrawn, env_steps,
          audit_fraction, config_json, waiting_labels, watch_first, gold_first, gold_pass, gold_rate, gold_margin,
          campaign, created_at, updated_at)
          VALUES ('old', 'walker_walk', 'pebble', 'human', 'stopped', 10, 0, 0, 0, 0.1, '{}', 0, 1, 0, 0, 0, 0.5,
          0, '2026-01-01 00:00:00', '2026-01-01 00:00:00');
        INSERT INTO pairs (id, run_id, env, segment_length, payload, tags, meta, created_at, render_status,
          render_attempts, labels_wanted, labels_count)
          VALUES ('p1', 'old', 'walker_walk', 8, x'00', '[]', '{}', '2026-01-01 00:00:00', 'ready', 0, 1, 1);
        INSERT INTO labels (id, pair_id, source, choice, created_at, excluded)
          VALUES (1, 'p1', 'oracle', 'left', '2026-01-01 00:00:01', 0);
        DROP TABLE pair_beliefs;
        DROP INDEX ix_pairs_run_gold_id;
        UPDATE preflab_schema SET version = 2;
    """)
    con.close()
    engine = make_engine(f"sqlite:///{path}")
    changes = migrate(engine)
    assert "table pair_beliefs" in changes and "index ix_pairs_run_gold_id" in changes
    assert any(c.startswith("step 3:") for c in changes) and latest_version() >= 3
    with engine.connect() as conn:
        assert current_version(conn) == latest_version()
        assert conn.exec_driver_sql("SELECT pair_id, choice FROM labels").all() == [("p1", "left")]
    assert migrate(engine) == []
    engine.dispose()
