"""Query samplers: uniform draws distinct pairs, uncertainty samplers pick the top scores."""

import numpy as np
import pytest
from synthetic import make_pairs

from learner.config import RewardConfig
from learner.queries import SAMPLERS, select_queries
from learner.reward_model import RewardEnsemble


class FixedScores:
    """A stand-in model whose disagreement / entropy are given arrays."""

    def __init__(self, dis, ent):
        self.dis, self.ent = np.asarray(dis), np.asarray(ent)

    def disagreement(self, pairs):
        return self.dis

    def entropy(self, pairs):
        return self.ent


def test_registry_names():
    assert set(SAMPLERS) >= {"uniform", "disagreement", "entropy"}


def test_uniform_distinct_and_seeded():
    cands = make_pairs(50)
    idx = select_queries("uniform", cands, 20, None, np.random.default_rng(0))
    assert len(set(idx.tolist())) == 20 and idx.min() >= 0 and idx.max() < 50
    np.testing.assert_array_equal(idx, select_queries("uniform", cands, 20, None, np.random.default_rng(0)))


def test_disagreement_picks_highest_std():
    cands = make_pairs(6)
    model = FixedScores([0.1, 0.5, 0.05, 0.3, 0.4, 0.0], np.zeros(6))
    idx = select_queries("disagreement", cands, 3, model, np.random.default_rng(0))
    np.testing.assert_array_equal(idx, [1, 4, 3])


def test_entropy_picks_highest_entropy():
    cands = make_pairs(5)
    model = FixedScores(np.zeros(5), [0.6, 0.69, 0.1, 0.2, 0.65])
    np.testing.assert_array_equal(select_queries("entropy", cands, 2, model, np.random.default_rng(0)), [1, 4])


def test_disagreement_with_real_ensemble_matches_member_std():
    cands = make_pairs(40, h=5)
    model = RewardEnsemble(4, 2, RewardConfig(reward_hidden_dim=16, reward_hidden_depth=2), seed=0)
    std = model.member_probs(cands).std(0)
    idx = select_queries("disagreement", cands, 5, model, np.random.default_rng(0))
    assert set(idx.tolist()) == set(np.argsort(-std)[:5].tolist())
    assert std[idx].min() >= np.delete(std, idx).max()


def test_n_larger_than_pool_is_clipped():
    assert len(select_queries("uniform", make_pairs(4), 10, None, np.random.default_rng(0))) == 4


def test_unknown_scheme_lists_valid_ones():
    with pytest.raises(ValueError, match="disagreement, entropy, uniform"):
        select_queries("kcenter", make_pairs(4), 2, None, np.random.default_rng(0))
