"""State-entropy reward: k-NN distances and running normalisation."""

import numpy as np
import torch

from learner.unsup import RunningStd, StateEntropyReward, knn_distance


def test_knn_distance_matches_brute_force_across_chunks():
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.standard_normal((20, 4)), dtype=torch.float32)
    pool = torch.as_tensor(rng.standard_normal((300, 4)), dtype=torch.float32)
    got = knn_distance(x, pool, k=5, chunk=64)
    d = torch.cdist(x, pool).sort(dim=1).values[:, 5]
    torch.testing.assert_close(got, d)


def test_points_in_the_pool_count_themselves_as_neighbour_zero():
    pool = torch.tensor([[0.0], [1.0], [3.0], [6.0]])
    # k=1 skips the point itself: the nearest other point.
    torch.testing.assert_close(knn_distance(pool, pool, k=1), torch.tensor([1.0, 1.0, 2.0, 3.0]))


def test_running_std_matches_numpy():
    rs = RunningStd(eps=1e-12)
    data = np.random.default_rng(1).normal(3.0, 2.0, 5000)
    for chunk in np.array_split(data, 17):
        rs.update(chunk)
    assert abs(rs.mean - data.mean()) < 1e-6 and abs(rs.std - data.std()) < 1e-6


def test_sparse_states_get_more_reward():
    rng = np.random.default_rng(2)
    pool = np.concatenate([rng.normal(0, 0.01, (200, 2)), rng.normal(5, 1.0, (20, 2))]).astype(np.float32)
    reward = StateEntropyReward(k=5)
    r = reward(pool, pool)[:, 0]
    assert r.shape == (220,)
    assert r[200:].mean() > 10 * r[:200].mean()  # the spread-out cluster is the novel one
