"""learner/beliefs.py: per-step reward strips and P after each fit, handed to a sink that takes them."""

import numpy as np
import pytest
import torch

from learner.beliefs import pair_beliefs, report_beliefs
from learner.config import RewardConfig
from learner.loop import Learner
from learner.metrics import Beliefs, ListSink
from learner.reward_model import RewardEnsemble, pair_tensor
from learner.types import PairBatch, SegmentBatch
from tests.learner.test_loop import tiny


class BeliefListSink(ListSink):
    """A ``ListSink`` that also keeps every fit's beliefs (a ``BeliefSink``)."""

    def __init__(self):
        super().__init__()
        self.beliefs: list[Beliefs] = []

    def write_beliefs(self, beliefs: Beliefs) -> None:
        self.beliefs.append(beliefs)


def _pairs(rng, n=7, h=6, obs=4, act=2) -> PairBatch:
    def seg():
        return SegmentBatch(rng.standard_normal((n, h, obs)).astype(np.float32),
                            rng.uniform(-1, 1, (n, h, act)).astype(np.float32), rng.random((n, h)).astype(np.float32),
                            np.arange(n, dtype=np.int64))  # fmt: skip

    return PairBatch(seg(), seg())


def test_strips_and_p_are_the_members_mean_and_spread():
    rng = np.random.default_rng(0)
    model = RewardEnsemble(4, 2, RewardConfig(reward_hidden_dim=8, reward_hidden_depth=1), seed=1)
    pairs = _pairs(rng)
    mean, std, p, p_std = pair_beliefs(model, pairs)
    assert mean.shape == std.shape == (7, 2, 6) and p.shape == p_std.shape == (7,)
    with torch.no_grad():
        r = model.pair_rewards(pair_tensor(pairs)).numpy()  # (E, N, 2, H)
    np.testing.assert_allclose(mean, r.mean(0), atol=1e-6)
    np.testing.assert_allclose(std, r.std(0), atol=1e-6)
    members = model.member_probs(pairs)  # (E, N)
    np.testing.assert_allclose(p, members.mean(0), atol=1e-6)
    np.testing.assert_allclose(p_std, model.disagreement(pairs), atol=1e-6)
    # P is the Bradley-Terry probability of the summed strips, member by member.
    ret = r.sum(-1)
    np.testing.assert_allclose(p, (1 / (1 + np.exp(-(ret[:, :, 0] - ret[:, :, 1])))).mean(0), atol=1e-6)


def test_chunks_give_the_same_beliefs(monkeypatch):
    rng = np.random.default_rng(3)
    model = RewardEnsemble(4, 2, RewardConfig(reward_hidden_dim=8, reward_hidden_depth=1), seed=2)
    pairs = _pairs(rng, n=11)
    whole = pair_beliefs(model, pairs)
    monkeypatch.setattr("learner.beliefs.CHUNK_PAIRS", 4)
    for a, b in zip(whole, pair_beliefs(model, pairs)):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_loop_reports_beliefs_after_every_fit_on_the_judged_window():
    sink = BeliefListSink()
    learner = Learner(tiny("crop_margin=2"), sink=sink)
    learner.run()
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert [b.fit for b in sink.beliefs] == [1, 2, 3] and len(fits) == 3
    assert [b.env_step for b in sink.beliefs] == [r["env_step"] for r in fits]
    assert [len(b.pair_ids) for b in sink.beliefs] == [10, 20, 25]  # every labeled pair (nothing pending here)
    last = sink.beliefs[-1]
    assert last.pair_ids == learner.labeled_ids
    assert last.reward_mean.shape == (25, 2, 10)  # H = segment_length: the margins are cut off
    mean, _, p, _ = pair_beliefs(learner.reward_model, learner.labeled.window(2))
    np.testing.assert_allclose(last.reward_mean, mean, atol=1e-6)
    np.testing.assert_allclose(last.p_left, p, atol=1e-6)
    assert learner.timings["beliefs"] > 0 and learner.timings["beliefs_write"] >= 0


def test_pending_pairs_get_beliefs_too_and_a_plain_sink_costs_nothing():
    learner = Learner(tiny(), sink=BeliefListSink())
    learner.run(201)  # the first session (at step 200) is answered and fitted
    assert learner.fits == 1
    learner.ask()  # a session that waits for its answers
    out = report_beliefs(learner)
    assert out.pair_ids == learner.labeled_ids + list(learner.pending) and len(learner.pending) == 10
    plain = Learner(tiny())
    plain.run(201)
    assert report_beliefs(plain) is None and "beliefs" not in plain.timings


@pytest.mark.parametrize("method", ["pebble", "strapper"])
def test_a_belief_sink_changes_nothing_in_the_run(method):
    runs = []
    for sink in (ListSink(), BeliefListSink()):
        learner = Learner(tiny(f"method={method}", "steps=400"), sink=sink)
        learner.run()
        runs.append((sink.records, learner.buffer.rewards[:400].copy(), learner.rng.bit_generator.state))
    assert runs[0][0] == runs[1][0] and runs[0][2] == runs[1][2]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
