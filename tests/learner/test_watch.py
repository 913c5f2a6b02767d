"""learner/watch.py: after a self-training fit, a sample of its kept pseudo-labels goes to a sink that takes them."""

import numpy as np
import pytest

from learner.beliefs import pair_beliefs
from learner.loop import Learner
from learner.metrics import PSEUDO_SAMPLE as SAMPLE
from learner.metrics import ListSink, PseudoLabels
from learner.unlabeled import pair_truth
from tests.learner.test_beliefs import BeliefListSink
from tests.learner.test_loop import tiny

STRAPPER = ("method=strapper", "semi_threshold=0.6", "crop_margin=2")


class PseudoListSink(ListSink):
    """A ``ListSink`` that also keeps every fit's pseudo-label sample (a ``PseudoLabelSink``)."""

    def __init__(self, pseudo_sample: int = SAMPLE):
        super().__init__()
        self.pseudo_sample = pseudo_sample
        self.samples: list[PseudoLabels] = []

    def write_pseudo_labels(self, sample: PseudoLabels) -> None:
        self.samples.append(sample)


def test_each_strapper_fit_hands_over_a_sample_of_what_its_last_round_kept():
    sink = PseudoListSink()
    learner = Learner(tiny(*STRAPPER), sink=sink)
    learner.run()
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert [s.fit for s in sink.samples] == [1, 2, 3] and len(fits) == 3
    assert [s.env_step for s in sink.samples] == [r["env_step"] for r in fits]
    for s, rec in zip(sink.samples, fits):
        assert "pseudo_kept" not in rec  # indices never reach the metrics stream
        assert s.kept == rec["pseudo_labels"] and s.candidates == rec["pseudo_label_candidates"] and s.round == 1
        assert len(s.p_teacher) == min(SAMPLE, s.kept) > 0
        np.testing.assert_allclose(s.confidence, np.maximum(s.p_teacher, 1 - s.p_teacher))
        assert (s.confidence >= 0.6).all()  # kept: at least τ
        # The judged window (H = 10) of buffer segments, with the physics states that render them.
        assert s.pairs.left.obs.shape[1] == 10 and s.pairs.left.states.shape[:2] == (len(s.p_teacher), 10)
        for seg in (s.pairs.left, s.pairs.right):
            idx = seg.starts[:, None] + np.arange(10)
            np.testing.assert_array_equal(seg.states, learner.buffer.states[idx])
            np.testing.assert_array_equal(seg.true_rewards, learner.buffer.true_rewards[idx])
        np.testing.assert_array_equal(s.truth, pair_truth(s.pairs))  # the simulator's own preference
    last = sink.samples[-1]
    mean, _, p, p_std = pair_beliefs(learner.reward_model, last.pairs)  # the student as the fit left it
    np.testing.assert_allclose(last.p_student, p, atol=1e-6)
    np.testing.assert_allclose(last.p_student_std, p_std, atol=1e-6)
    np.testing.assert_allclose(last.reward_mean, mean, atol=1e-6)
    assert learner.timings["pseudo_sample"] > 0 and learner.timings["pseudo_sample_write"] >= 0


def test_the_sink_says_how_many_and_methods_without_rounds_hand_over_none():
    few = PseudoListSink(pseudo_sample=3)
    Learner(tiny(*STRAPPER, "steps=400"), sink=few).run()
    assert [len(s.p_teacher) for s in few.samples] == [3, 3]
    none = PseudoListSink(pseudo_sample=0)
    Learner(tiny(*STRAPPER, "steps=400"), sink=none).run()
    assert none.samples == []
    pebble = PseudoListSink()
    Learner(tiny("method=pebble", "steps=400"), sink=pebble).run()
    assert pebble.samples == [] and len([r for r in pebble.records if r["event"] == "feedback"]) == 2


@pytest.mark.parametrize("method", ["surf", "pl", "fixmatch"])
def test_online_pseudo_labeling_hands_over_the_pairs_it_kept_with_the_p_that_kept_them(method):
    sink = PseudoListSink()
    learner = Learner(tiny(*STRAPPER, f"method={method}", "steps=400"), sink=sink)
    learner.run()
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert len(fits) == 2 and len(sink.samples) == sum(r["pseudo_labels"] > 0 for r in fits) > 0
    for s in sink.samples:
        rec = next(r for r in fits if r["env_step"] == s.env_step)
        assert s.kept == rec["pseudo_labels"] and s.candidates == rec["pseudo_label_candidates"] and s.round == 1
        assert len(s.p_teacher) == min(SAMPLE, s.kept)
        assert ((s.p_teacher >= 0.6) | (s.p_teacher <= 0.4)).all()  # each was kept: P at τ or beyond
        np.testing.assert_array_equal(s.truth, pair_truth(s.pairs))
        assert s.pairs.left.obs.shape[1] == 10  # the judged window, as for strapper's


def test_a_fit_in_the_background_hands_over_its_sample_when_it_is_applied():
    sink = PseudoListSink()
    learner = Learner(tiny(*STRAPPER, "steps=400", "fit_in_background=true"), sink=sink)
    learner.run()
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert [s.fit for s in sink.samples] == [1, 2]
    assert [s.env_step for s in sink.samples] == [r["env_step"] for r in fits]
    assert all(s.kept == r["pseudo_labels"] for s, r in zip(sink.samples, fits))
    _, _, p, _ = pair_beliefs(learner.reward_model, sink.samples[-1].pairs)  # the fitted copy, once applied
    np.testing.assert_allclose(sink.samples[-1].p_student, p, atol=1e-6)


@pytest.mark.parametrize("method", ["strapper", "ns", "surf"])
def test_a_watching_sink_changes_nothing_in_the_run(method):
    runs = []
    for sink in (ListSink(), BeliefListSink(), PseudoListSink()):
        learner = Learner(tiny(*STRAPPER, f"method={method}", "steps=400"), sink=sink)
        learner.run()
        runs.append((sink.records, learner.buffer.rewards[:400].copy(), learner.rng.bit_generator.state))
    for other in runs[1:]:
        assert other[0] == runs[0][0] and other[2] == runs[0][2]
        np.testing.assert_array_equal(other[1], runs[0][1])
