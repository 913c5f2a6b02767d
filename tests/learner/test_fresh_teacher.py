"""``LoopConfig.fresh_teacher`` (issue 24): in the loop's later sessions, ns and strapper fit their teacher from
fresh weights, so a session is the one fit the reward benchmark validated; other methods continue their model."""

import numpy as np
import pytest
from synthetic import make_pairs, oracle_labels

import learner.loop as loop_module
from learner.config import RewardConfig, SemiConfig, apply_overrides, preset
from learner.loop import Learner
from learner.metrics import ListSink
from learner.reward_model import RewardEnsemble
from learner.semi import train_reward
from learner.semi_base import checksum

RCFG = RewardConfig(reward_hidden_dim=16, reward_hidden_depth=2, reward_batch_size=32, reward_lr=3e-3)
SCFG = SemiConfig(semi_crop_window=2, semi_crop_range=2, semi_threshold=0.5)


def _fit(method: str, model_seed: int, fresh: bool) -> float:
    lab, unl = make_pairs(48, h=14, seed=0), make_pairs(96, h=14, seed=1)
    model = RewardEnsemble(4, 2, RCFG, seed=model_seed)
    train_reward(method, model, lab, oracle_labels(lab), unl, SCFG, np.random.default_rng(5), margin=2, updates=15,
                 fresh_teacher=fresh)  # fmt: skip
    return checksum(model)


@pytest.mark.parametrize("method", ["strapper", "ns", "strapper-paper"])
def test_a_fresh_teacher_owes_nothing_to_the_weights_it_was_handed(method):
    # Two models with different weights, the same fit generator: with a fresh teacher the same model comes out.
    assert _fit(method, 0, fresh=True) == pytest.approx(_fit(method, 1, fresh=True), abs=0, rel=1e-12)
    assert _fit(method, 0, fresh=False) != pytest.approx(_fit(method, 1, fresh=False), rel=1e-6)


def test_methods_without_a_teacher_continue_their_model_whatever_the_flag():
    assert _fit("pebble", 0, fresh=True) == pytest.approx(_fit("pebble", 0, fresh=False), abs=0, rel=1e-12)
    assert _fit("pebble", 0, fresh=True) != pytest.approx(_fit("pebble", 1, fresh=True), rel=1e-6)


TINY = [
    "steps=700", "seed_steps=100", "unsup_steps=100", "feedback_every=150", "budget=25", "queries_per_session=10",
    "segment_length=10", "hidden_dim=16", "batch_size=32", "reward_hidden_dim=16", "reward_hidden_depth=1",
    "reward_updates=20", "reward_update_epochs=0", "eval_pairs=32", "threads=1", "eval_episodes=1",
    "method=strapper", "semi_threshold=0.6",
]  # fmt: skip


@pytest.mark.parametrize("fresh", [True, False])
def test_the_loop_asks_for_a_fresh_teacher_after_its_first_fit_only(monkeypatch, fresh):
    asked, real = [], loop_module.train_reward

    def spy(*args, **kwargs):
        asked.append(kwargs["fresh_teacher"])
        return real(*args, **kwargs)

    monkeypatch.setattr(loop_module, "train_reward", spy)
    cfg = apply_overrides(preset("cpu", "cartpole_swingup"), [*TINY, f"fresh_teacher={str(fresh).lower()}"])
    Learner(cfg, sink=ListSink()).run()
    assert asked == [False] + [fresh] * (len(asked) - 1) and len(asked) == 3
