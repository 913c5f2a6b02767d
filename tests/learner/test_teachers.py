"""ScriptedTeacher behaviours against B-Pref's formulas (statistical checks use fixed seeds)."""

import math

import numpy as np
import pytest
from synthetic import make_pairs, pairs_with_returns

from learner.teachers import ScriptedTeacher, TeacherConfig, make_teacher, parse_teacher_spec, segment_margin
from learner.types import PairBatch, SegmentBatch


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_oracle_prefers_higher_return():
    pairs = make_pairs(500, seed=1)
    y = make_teacher("oracle", seed=0).label(pairs)
    expected = pairs.left.true_rewards.sum(1) >= pairs.right.true_rewards.sum(1)
    np.testing.assert_array_equal(y, expected.astype(np.float32))
    assert y.dtype == np.float32 and set(np.unique(y)) == {0.0, 1.0}


def test_stochastic_left_rate_matches_bradley_terry():
    # 20k pairs in 4 groups with fixed ΔR; the left-rate in each is σ(β ΔR) within 3 binomial sd.
    beta, deltas = 2.0, np.array([-1.0, -0.25, 0.3, 1.2])
    d = np.repeat(deltas, 5000)
    pairs = pairs_with_returns(1.0 + d, np.ones_like(d))
    y = make_teacher(f"stochastic:beta={beta}", seed=3).label(pairs)
    for delta in deltas:
        rate, p = y[d == delta].mean(), _sigmoid(beta * delta)
        assert abs(rate - p) < 3 * math.sqrt(p * (1 - p) / 5000), (delta, rate, p)


def test_stochastic_default_beta_is_bpref_noisy():
    assert parse_teacher_spec("stochastic").teacher_beta == 1.0


def test_myopic_weights_recent_steps():
    # Left earns 1 at the first step, right 0.5 at the last: undiscounted left wins, with γ=0.9 over
    # H=10 the first step weighs 0.9^9 = 0.387 < 0.5, so right wins.
    h, n = 10, 4
    rl, rr = np.zeros((n, h), np.float32), np.zeros((n, h), np.float32)
    rl[:, 0], rr[:, -1] = 1.0, 0.5
    z = np.zeros((n, h, 1), np.float32)
    pairs = PairBatch(SegmentBatch(z, z, rl, np.zeros(n, np.int64)), SegmentBatch(z, z, rr, np.zeros(n, np.int64)))
    assert (make_teacher("oracle", 0).label(pairs) == 1.0).all()
    assert (make_teacher("myopic:gamma=0.9", 0).label(pairs) == 0.0).all()
    # Threshold case: weight of step 0 is exactly γ^(H-1); 0.6 > 0.5 flips back to left.
    assert (make_teacher(f"myopic:gamma={0.6 ** (1 / 9)}", 0).label(pairs) == 1.0).all()


def test_mistake_flip_rate():
    pairs = make_pairs(20000, seed=2)
    truth = make_teacher("oracle", 0).label(pairs)
    y = make_teacher("mistake:eps=0.2", seed=5).label(pairs)
    rate = (y != truth).mean()
    assert abs(rate - 0.2) < 3 * math.sqrt(0.2 * 0.8 / 20000)


def test_skip_when_both_returns_below_threshold():
    teacher = ScriptedTeacher(TeacherConfig(teacher_eps_skip=0.5), seed=0, margin=2.0)  # threshold 1.0
    pairs = pairs_with_returns(np.array([0.5, 0.99, 1.5, 0.2, 3.0]), np.array([0.9, 0.3, 0.1, 1.01, 2.0]))
    y = teacher.label(pairs)
    np.testing.assert_array_equal(np.isnan(y), [True, True, False, False, False])
    np.testing.assert_array_equal(y[2:], [1.0, 0.0, 1.0])


def test_equal_when_returns_close():
    teacher = make_teacher("equal:eps=0.1", seed=0)
    teacher.set_margin(10.0)  # threshold 1.0
    pairs = pairs_with_returns(np.array([5.0, 5.0, 5.0, 5.0]), np.array([5.9, 4.2, 6.5, 3.0]))
    np.testing.assert_array_equal(teacher.label(pairs), [0.5, 0.5, 0.0, 1.0])


def test_threshold_falls_back_to_batch_mean_return():
    teacher = make_teacher("equal:eps=0.5", seed=0)
    pairs = pairs_with_returns(np.array([1.0, 3.0]), np.array([1.5, 6.0]))  # mean 2.875 -> thr 1.4375
    assert teacher.thresholds(np.array([1.0, 3.0, 1.5, 6.0]))[1] == pytest.approx(1.4375)
    np.testing.assert_array_equal(teacher.label(pairs), [0.5, 0.0])


def test_segment_margin_is_bpref_formula():
    assert segment_margin(np.array([100.0, 300.0]), episode_length=500, segment_length=50) == pytest.approx(20.0)


def test_same_seed_same_labels():
    pairs = make_pairs(300, seed=4)
    a = make_teacher("stochastic:beta=0.5,eps_mistake=0.1", 7).label(pairs)
    b = make_teacher("stochastic:beta=0.5,eps_mistake=0.1", 7).label(pairs)
    np.testing.assert_array_equal(a, b)


def test_spec_parsing():
    assert parse_teacher_spec("oracle") == TeacherConfig()
    assert parse_teacher_spec("mistake:eps=0.2").teacher_eps_mistake == 0.2
    cfg = parse_teacher_spec("myopic:gamma=0.8,teacher_eps_skip=0.1")
    assert (cfg.teacher_gamma, cfg.teacher_eps_skip) == (0.8, 0.1)
    with pytest.raises(ValueError, match="valid: equal, mistake, myopic, oracle, skip, stochastic"):
        parse_teacher_spec("sloppy")
    for bad in ("oracle:eps=0.1", "mistake:rate=0.1", "mistake:eps", "mistake:eps=abc"):
        with pytest.raises(ValueError):
            parse_teacher_spec(bad)


def test_empty_batch():
    assert make_teacher("skip", 0).label(make_pairs(0)).shape == (0,)
