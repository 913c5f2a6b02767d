"""SAC: shapes, bounds, a falling critic loss on a fixed batch, checkpoint round trip, determinism."""

import numpy as np
import torch

from learner.config import SACConfig
from learner.replay import Batch
from learner.sac import SAC

TINY = SACConfig(hidden_dim=32, hidden_depth=2, batch_size=64)


def _batch(rng, b=64, obs=5, act=2):
    return Batch(rng.standard_normal((b, obs), dtype=np.float32), rng.uniform(-1, 1, (b, act)).astype(np.float32),
                 rng.standard_normal((b, 1), dtype=np.float32), rng.standard_normal((b, obs), dtype=np.float32),
                 np.ones((b, 1), np.float32))


def test_actions_are_bounded_and_log_probs_finite():
    agent = SAC(5, 2, TINY, seed=0)
    a, logp = agent.actor(torch.randn(100, 5) * 10)
    assert a.shape == (100, 2) and logp.shape == (100, 1)
    assert a.abs().max() <= 1 and torch.isfinite(logp).all()
    assert agent.act(np.zeros(5, np.float32)).shape == (2,)


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    agent = SAC(3, 1, TINY, seed=0)
    obs = torch.randn(1, 3)
    mu, log_std = agent.actor.net(obs).chunk(2, -1)
    lo, hi = TINY.log_std_bounds
    std = (lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1)).exp()
    a, logp = agent.actor(obs)
    u = torch.atanh(a.clamp(-0.999999, 0.999999))
    expected = torch.distributions.Normal(mu, std).log_prob(u) - torch.log(1 - a**2 + 1e-12)
    torch.testing.assert_close(logp, expected.sum(-1, keepdim=True), atol=2e-3, rtol=1e-3)


def test_critic_loss_falls_on_a_fixed_batch():
    agent = SAC(5, 2, TINY, seed=0)
    batch = _batch(np.random.default_rng(0))
    first = [agent.update(batch)["critic_loss"] for _ in range(5)]
    for _ in range(400):
        last = agent.update(batch)["critic_loss"]
    assert last < 0.3 * np.mean(first)


def test_temperature_moves_toward_target_entropy():
    agent = SAC(5, 2, TINY, seed=0)
    batch = _batch(np.random.default_rng(0))
    a0 = agent.alpha.item()
    for _ in range(50):
        m = agent.update(batch)
    assert m["alpha"] != a0


def test_target_network_trails_the_critic():
    agent = SAC(5, 2, TINY, seed=0)
    batch = _batch(np.random.default_rng(0))
    agent.update(batch)  # update 0 also makes an EMA step
    w, wt = agent.critic.weights[0], agent.critic_target.weights[0]
    assert not torch.equal(w, wt)
    # The target moved by exactly tau of the gap: target = old + tau (critic - old).
    before = wt.detach().clone()
    agent.updates = 2  # next update makes an EMA step
    agent.update(batch)
    torch.testing.assert_close(wt, before + TINY.tau * (agent.critic.weights[0] - before))


def test_state_dict_round_trip_gives_identical_updates():
    rng = np.random.default_rng(0)
    a = SAC(5, 2, TINY, seed=0)
    for _ in range(5):
        a.update(_batch(rng))
    b = SAC(5, 2, TINY, seed=1)
    b.load_state_dict(a.state_dict())
    batch = _batch(rng)
    torch.manual_seed(3)
    ma = a.update(batch)
    torch.manual_seed(3)
    mb = b.update(batch)
    assert ma == mb


def test_same_seed_same_agent():
    a, b = SAC(5, 2, TINY, seed=4), SAC(5, 2, TINY, seed=4)
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
