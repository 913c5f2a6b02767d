"""The PEBBLE loop on a tiny config: schedule, budget, relabeling, determinism, evaluation, memory budget."""

import math

import numpy as np
import pytest
import torch

from learner.config import apply_overrides, preset
from learner.envs import make_env
from learner.evaluate import eval_seeds
from learner.loop import Learner
from learner.metrics import ListSink

TINY = [
    "steps=700", "seed_steps=100", "unsup_steps=100", "feedback_every=150", "budget=25",
    "queries_per_session=10", "segment_length=10", "hidden_dim=16", "batch_size=32",
    "reward_hidden_dim=16", "reward_hidden_depth=1", "reward_updates=20", "reward_update_epochs=0", "eval_pairs=32",
    "threads=1", "eval_episodes=1",  # the cpu preset's eval_every: only the final evaluation, one episode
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


def test_evaluation_leaves_training_as_it_was(tmp_path):
    runs = {}
    for every in (0, 150):
        sink = ListSink()
        learner = Learner(tiny("steps=400", f"eval_every={every}"), sink=sink, checkpoint_dir=tmp_path / str(every))
        learner.run()
        runs[every] = (sink.records, learner, torch.get_rng_state())
    (plain, a, torch_a), (with_eval, b, torch_b) = runs[0], runs[150]
    evals = [r for r in with_eval if r["event"] == "eval"]
    assert [r["env_step"] for r in evals] == [150, 300, 400]  # every 150 steps, and once at the end
    assert all(r["episodes"] == 1 and math.isfinite(r["return"]) and "success" not in r for r in evals)
    assert [r["labels_used"] for r in evals] == [0, 10, 20]  # sessions at 200 and 350
    assert not [r for r in plain if r["event"] == "eval"]
    assert [r for r in with_eval if r["event"] != "eval"] == plain  # episodes and sessions, value for value
    for p, q in zip(a.agent.actor.parameters(), b.agent.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    assert a.agent.updates == b.agent.updates and a.rng.bit_generator.state == b.rng.bit_generator.state
    assert torch.equal(torch_a, torch_b)
    np.testing.assert_array_equal(a.buffer.obs[:400], b.buffer.obs[:400])
    np.testing.assert_array_equal(a.buffer.rewards[:400], b.buffer.rewards[:400])
    # A finished run resumed from its last checkpoint does not evaluate the last step again.
    sink = ListSink()
    Learner.resume(tiny("steps=400", "eval_every=150"), tmp_path / "150", sink=sink).run()
    assert not [r for r in sink.records if r["event"] == "eval"]


def test_evaluation_plays_the_actors_mean_action():
    learner = Learner(tiny("method=sac"))
    learner.run(300)  # some SAC updates: the actor is not its initial self
    rec = learner.evaluate()
    env = make_env("cartpole_swingup", seed=0)
    obs, total, done = env.reset(seed=eval_seeds(0, 1)[0]), 0.0, False
    sampled_differs = False
    while not done:
        with torch.no_grad():
            mu, _ = learner.agent.actor.net(torch.as_tensor(obs)[None]).chunk(2, dim=-1)  # (1, A) each
        action = torch.tanh(mu)[0].numpy()
        sampled_differs |= not np.allclose(learner.agent.act(obs), action)
        res = env.step(action)
        total, obs, done = total + res.reward, res.obs, res.truncated or res.terminated
    assert rec["return"] == pytest.approx(total, rel=1e-9) and rec["return_std"] == 0.0
    assert sampled_differs  # sampling would have been a different policy
    assert learner.last_eval_step == 300 and learner.timings["eval"] > 0


def test_every_method_of_a_run_seed_is_evaluated_on_the_same_episodes():
    pebble, sac = Learner(tiny()), Learner(tiny("method=sac"))
    assert pebble.evaluator is None  # nothing is built until the first evaluation
    # Untrained, both actors are the seed's initial weights: the same episodes give the same record.
    assert pebble.evaluate() == sac.evaluate()
    assert pebble.evaluator.seeds == sac.evaluator.seeds == eval_seeds(0, 1)
    with pytest.raises(ValueError, match="eval_episodes must be in 1..100"):
        Learner(tiny("eval_episodes=0"))
    Learner(tiny("eval_episodes=0", "eval_every=0"))  # evaluation off: any count will do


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
