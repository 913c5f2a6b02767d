"""The PEBBLE loop on a tiny config: schedule, budget, relabeling, determinism, memory budget."""

import math

import numpy as np
import pytest

from learner.config import apply_overrides, preset
from learner.loop import Learner
from learner.metrics import ListSink

TINY = [
    "steps=700", "seed_steps=100", "unsup_steps=100", "feedback_every=150", "budget=25",
    "queries_per_session=10", "segment_length=10", "hidden_dim=16", "batch_size=32",
    "reward_hidden_dim=16", "reward_hidden_depth=1", "reward_updates=20", "reward_update_epochs=0", "eval_pairs=32",
    "threads=1",
]


def tiny(*extra, env="cartpole_swingup"):
    return apply_overrides(preset("cpu", env), TINY + list(extra))


def test_feedback_schedule_and_budget():
    sink = ListSink()
    learner = Learner(tiny(), sink=sink)
    learner.run()
    sessions = [r for r in sink.records if r["event"] == "feedback"]
    # First session right after seed + unsup steps, then every feedback_every steps until the budget.
    assert [r["env_step"] for r in sessions] == [200, 350, 500]
    assert [r["labels_used"] for r in sessions] == [10, 20, 25]  # the last session takes what is left
    assert learner.labels_used == 25 and len(learner.labels) == 25
    assert all(0.0 <= r["reward_accuracy"] <= 1.0 for r in sessions)
    assert learner.step_count == 700 and learner.buffer.size == 700


def test_buffer_holds_the_learned_reward_after_feedback():
    learner = Learner(tiny())
    learner.run(400)
    predicted = learner.reward_model.predict(learner.buffer.obs[:400], learner.buffer.actions[:400])
    np.testing.assert_allclose(learner.buffer.rewards[:400], predicted, rtol=1e-4, atol=1e-5)
    assert not np.allclose(learner.buffer.rewards[:400], learner.buffer.true_rewards[:400])


def test_plain_sac_stores_the_true_reward_and_asks_nothing():
    sink = ListSink()
    learner = Learner(tiny("method=sac"), sink=sink)
    learner.run(300)
    assert learner.reward_model is None and learner.labels_used == 0
    np.testing.assert_array_equal(learner.buffer.rewards[:300], learner.buffer.true_rewards[:300])
    assert not [r for r in sink.records if r["event"] == "feedback"]


def test_same_seed_same_run():
    runs = []
    for _ in range(2):
        sink = ListSink()
        learner = Learner(tiny("steps=1200"), sink=sink)
        learner.run()
        runs.append((sink.records, learner.buffer.rewards[:1200].copy()))
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    episodes = [r for r in runs[0][0] if r["event"] == "episode"]
    assert len(episodes) == 1 and math.isfinite(episodes[0]["episode_return"])


def test_a_buffer_that_cannot_fit_is_refused_before_allocation():
    with pytest.raises(MemoryError, match="replay buffer needs .* GiB"):
        Learner(tiny("steps=2000000000"))


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="unknown method 'rlhf'"):
        Learner(tiny("method=rlhf"))


class _Recorder:
    """An oracle that keeps what it was shown."""

    def __init__(self):
        from learner.teachers import ScriptedTeacher, TeacherConfig

        self.inner, self.seen = ScriptedTeacher(TeacherConfig(), 0), []

    def label(self, pairs):
        self.seen.append(pairs)
        return self.inner.label(pairs)


def test_queries_carry_margins_and_the_teacher_judges_the_centre():
    rec = _Recorder()
    learner = Learner(tiny("crop_margin=3"), teacher=rec)
    learner.run(360)
    h, m = 10, 3
    assert learner.labeled.left.obs.shape[1] == h + 2 * m  # stored with margins (SURF: H + 2w)
    shown = rec.seen[0]
    assert shown.left.obs.shape[1] == h  # the teacher sees H steps ...
    np.testing.assert_array_equal(shown.left.obs, learner.labeled.left.obs[: len(shown), m : m + h])  # the centre
    # The same H-step pairs handed back by a teacher (a crash-recovered fetch) are re-cut with margins.
    again = learner._with_margins(shown)
    np.testing.assert_array_equal(again.left.obs, learner.labeled.left.obs[: len(shown)])


def test_strapper_reports_pseudo_labels_and_their_accuracy_per_session():
    sink = ListSink()
    Learner(tiny("method=strapper", "semi_threshold=0.6"), sink=sink).run()
    sessions = [r for r in sink.records if r["event"] == "feedback"]
    assert len(sessions) == 3
    for r in sessions:
        assert r["pseudo_label_candidates"] == 10 * r["labels_used"]  # unlabeled ratio 10 (budget < 1000)
        assert 0 <= r["pseudo_labels"] <= r["pseudo_label_candidates"]
        assert r["pseudo_label_accuracy"] is None or 0.0 <= r["pseudo_label_accuracy"] <= 1.0
        assert r["updates"] == 20  # the schedule's (reward_updates=20), teacher and student alike
    assert any(r["pseudo_labels"] > 0 and r["pseudo_label_accuracy"] is not None for r in sessions)


def test_state_entropy_reward_is_of_the_sampled_states(monkeypatch):
    learner = Learner(tiny())
    learner.run(150)  # past seed steps, still pre-training (no fit yet)
    seen = {}
    batch = learner.buffer.sample(8, np.random.default_rng(0))
    monkeypatch.setattr(learner.buffer, "sample", lambda n, rng: batch)
    real = learner.entropy_reward

    def spy(states, pool):
        seen["states"] = states
        return real(states, pool)

    monkeypatch.setattr(learner, "entropy_reward", spy)
    learner._update()
    np.testing.assert_array_equal(seen["states"], batch.obs)  # B-Pref: entropy of obs, not next_obs
