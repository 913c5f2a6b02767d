"""Evaluation episodes: fixed env seeds apart from training's, the true reward, Meta-World success."""

import numpy as np
import pytest

from learner.envs import make_env
from learner.evaluate import Evaluator, eval_seeds


def test_eval_seeds_are_fixed_per_run_seed_and_apart_from_training_seeds():
    assert eval_seeds(0, 10) == list(range(10_000, 10_010))
    assert eval_seeds(3, 2) == [10_300, 10_301]
    assert eval_seeds(3, 2) == eval_seeds(3, 2)  # the same at every evaluation, for every method
    all_seeds = [s for run in range(50) for s in eval_seeds(run, 100)]
    assert len(set(all_seeds)) == len(all_seeds) and min(all_seeds) >= 10_000  # run seeds are 0..9999
    with pytest.raises(ValueError, match="eval_episodes must be in 1..100"):
        eval_seeds(0, 101)


def test_every_evaluation_replays_the_same_episodes_and_not_the_training_ones():
    ev = Evaluator("cartpole_swingup", run_seed=0, episodes=2)
    first = ev.run(lambda obs: np.zeros(1, np.float32))
    again = ev.run(lambda obs: np.zeros(1, np.float32))
    assert first == again and first["episodes"] == 2 and "success" not in first
    assert first["return_std"] > 0  # two different initial states
    starts = [ev.env.reset(seed=s) for s in ev.seeds]
    training_start = make_env("cartpole_swingup", seed=0).reset(seed=0)  # what Learner's env starts from
    assert not any(np.allclose(s, training_start) for s in starts)
    assert not np.allclose(starts[0], starts[1])


class _PressThenBackOff:
    """Meta-World's scripted button presser for the first 80 steps of each episode, then the hand pulls
    back: the button is pressed (success) around steps 58-110 and released by the episode's end."""

    def __init__(self, length: int = 500):
        from metaworld.policies import SawyerButtonPressV3Policy

        self.policy, self.length, self.calls = SawyerButtonPressV3Policy(), length, 0

    def __call__(self, obs):
        t = self.calls % self.length
        self.calls += 1
        return self.policy.get_action(obs) if t < 80 else np.array([0.0, -1.0, 1.0, 0.0])


@pytest.mark.filterwarnings("ignore:Constant:UserWarning")  # the scripted policy's gains, clipped by the env
def test_metaworld_success_counts_at_any_step_on_the_training_goal():
    ev = Evaluator("button-press", run_seed=0, episodes=2)
    train_env = make_env("button-press", seed=0)
    np.testing.assert_array_equal(ev.env.reset(seed=ev.seeds[0]), train_env.reset(seed=0))  # the run's goal
    result = ev.run(_PressThenBackOff())
    assert set(result) == {"return", "return_std", "episodes", "success"}
    # Meta-World's goal and start are fixed and its resets ignore seeds: the one distinct episode, once.
    assert result["success"] == 1.0 and result["episodes"] == 1 and result["return_std"] == 0.0
    again = make_env("button-press", seed=0)
    np.testing.assert_array_equal(again.reset(seed=ev.seeds[0] + 1), train_env.reset(seed=0))  # why once is enough
    # The same episode on the training env: successful on the way, not at its last step.
    policy, obs, flags, total = _PressThenBackOff(), train_env.reset(), [], 0.0
    for _ in range(500):
        res = train_env.step(policy(obs))
        obs, total = res.obs, total + res.reward
        flags.append(res.success)
    assert any(flags) and not flags[-1] and res.truncated
    assert result["return"] == pytest.approx(total)  # the true reward, summed
