"""ReplayBuffer: storage, segment sampling inside episodes, relabeling, state round trip."""

import numpy as np
import pytest

from learner.replay import ReplayBuffer


def _fill(buf, n, episode_len, obs_dim=3, act_dim=2):
    for t in range(n):
        ep = t // episode_len
        buf.add(np.full(obs_dim, t, np.float32), np.full(act_dim, -t, np.float32), 0.0, float(t),
                np.full(obs_dim, t + 1, np.float32), False, t % 7 == 0, np.full(buf.states.shape[1], t), ep)


def test_add_and_sample_shapes():
    buf = ReplayBuffer(100, 3, 2, state_dim=4)
    _fill(buf, 50, 10)
    b = buf.sample(16, np.random.default_rng(0))
    assert b.obs.shape == (16, 3) and b.actions.shape == (16, 2)
    assert b.rewards.shape == (16, 1) and b.not_dones.shape == (16, 1)
    np.testing.assert_array_equal(b.next_obs, b.obs + 1)  # transitions stay intact
    assert b.obs.max() < 50


def test_segments_never_cross_episode_boundaries():
    buf = ReplayBuffer(1000, 3, 2, state_dim=1)
    _fill(buf, 300, episode_len=60)
    rng = np.random.default_rng(0)
    starts = buf.segment_starts(500, 50, rng)
    assert len(starts) == 500
    # Step t sits in episode t // 60; a segment of 50 must start within the first 11 steps of one.
    assert np.all(starts % 60 <= 10)
    seg = buf.segments(starts, 50)
    assert seg.obs.shape == (500, 50, 3) and seg.states.shape == (500, 50, 1)
    np.testing.assert_array_equal(np.diff(seg.true_rewards, axis=1), 1.0)  # consecutive steps


def test_segments_across_ring_wrap_stay_consecutive():
    buf = ReplayBuffer(100, 3, 2, state_dim=1)
    _fill(buf, 250, episode_len=1000)  # one long episode; the ring has wrapped twice
    seg = buf.segments(buf.segment_starts(200, 20, np.random.default_rng(1)), 20)
    np.testing.assert_array_equal(np.diff(seg.true_rewards, axis=1), 1.0)
    assert seg.true_rewards.min() >= 150  # only the newest 100 steps are left


def test_too_few_steps_for_a_segment_is_an_error():
    buf = ReplayBuffer(100, 3, 2)
    _fill(buf, 10, 10)
    with pytest.raises(ValueError, match="fewer than one segment"):
        buf.segment_starts(1, 50, np.random.default_rng(0))


def test_relabel_changes_every_stored_reward():
    buf = ReplayBuffer(5000, 3, 2)
    _fill(buf, 4000, 100)
    before = buf.rewards[: buf.size].copy()
    buf.relabel(lambda o, a: o[:, 0] * 2.0 + 1.0, batch_size=777)
    after = buf.rewards[: buf.size]
    assert np.all(after != before)
    np.testing.assert_allclose(after, buf.obs[: buf.size, 0] * 2 + 1)
    assert np.all(buf.rewards[buf.size:] == 0)  # unused slots untouched


def test_state_dict_round_trip():
    a = ReplayBuffer(64, 3, 2, state_dim=2)
    _fill(a, 40, 8)
    b = ReplayBuffer(64, 3, 2, state_dim=2)
    b.load_state_dict(a.state_dict())
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    for x, y in zip(a.sample(8, rng1), b.sample(8, rng2)):
        np.testing.assert_array_equal(x, y)
    assert (b.ptr, b.size, b.total) == (a.ptr, a.size, a.total)


def test_nbytes_estimate_matches_allocation():
    est = ReplayBuffer.nbytes_for(1000, 24, 6, 19)
    real = ReplayBuffer(1000, 24, 6, 19).nbytes
    assert abs(est - real) / real < 0.05


def test_recent_episodes_restrict_segment_starts():
    buf = ReplayBuffer(1000, 3, 2, state_dim=1)
    _fill(buf, 600, episode_len=60)  # episodes 0..9
    starts = buf.segment_starts(300, 20, np.random.default_rng(0), recent_episodes=3)
    assert set(np.unique(buf.episodes[starts])) == {7, 8, 9}
    everywhere = buf.segment_starts(300, 20, np.random.default_rng(0))
    assert len(np.unique(buf.episodes[everywhere])) == 10
    # Across the ring's wrap point too: 1,000 slots, 1,500 steps written, episodes 15..24 held.
    wrap = ReplayBuffer(1000, 3, 2, state_dim=1)
    _fill(wrap, 1500, episode_len=60)
    starts = wrap.segment_starts(300, 20, np.random.default_rng(1), recent_episodes=2)
    assert set(np.unique(wrap.episodes[starts])) == {23, 24}
    np.testing.assert_array_equal(np.diff(wrap.segments(starts, 20).true_rewards, axis=1), 1.0)
