"""RewardEnsemble: batched forward, Bradley–Terry loss, training, inference helpers, checkpoints."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from synthetic import make_pairs, oracle_labels

from learner.config import RewardConfig
from learner.reward_model import RewardEnsemble, bt_loss, pair_tensor

TINY = RewardConfig(reward_hidden_dim=32, reward_hidden_depth=2, reward_batch_size=64, reward_lr=3e-3)


def tiny(seed=0, **kw):
    cfg = RewardConfig(**{**TINY.__dict__, **kw})
    return RewardEnsemble(4, 2, cfg, seed=seed)


def test_bt_loss_hand_computed():
    assert bt_loss(torch.zeros(3), torch.tensor([1.0, 0.0, 0.5])).item() == pytest.approx(math.log(2))
    # logit 2, y=1: -log σ(2); y=0: -log σ(-2) = 2 - log σ(2)... ; y=0.5: mean of both.
    a, b = math.log1p(math.exp(-2)), math.log1p(math.exp(2))
    out = bt_loss(torch.tensor([2.0, 2.0, 2.0]), torch.tensor([1.0, 0.0, 0.5]), reduction="none")
    np.testing.assert_allclose(out.numpy(), [a, b, (a + b) / 2], rtol=1e-6)
    # y = 0.5 is minimised at logit 0 (gradient zero there).
    logit = torch.zeros(1, requires_grad=True)
    bt_loss(logit, torch.tensor([0.5])).backward()
    assert logit.grad.item() == pytest.approx(0.0)


def test_batched_forward_equals_members():
    model = tiny()
    x = torch.randn(7, 6)
    shared = model.net(x)  # (E, 7)
    per_member_in = model.net(torch.randn(3, 7, 6) * 0 + x)  # (E, 7, D) path
    for e in range(3):
        ref = model.net.member(e)(x).squeeze(-1)
        torch.testing.assert_close(shared[e], ref)
        torch.testing.assert_close(per_member_in[e], ref)
    assert shared.shape == (3, 7)


def test_no_grad_forward_equals_grad_forward_across_blocks(monkeypatch):
    import learner.nets as rm

    monkeypatch.setattr(rm, "_INFER_ROWS", 4)  # blocks of 4 rows: 11 rows end in a partial block
    model = tiny()
    for x in (torch.randn(11, 6), torch.randn(3, 11, 6)):
        with_grad = model.net(x)
        with torch.no_grad():
            without = model.net(x)
        assert with_grad.requires_grad and not without.requires_grad
        torch.testing.assert_close(without, with_grad.detach())


def test_ensemble_linear_gradients():
    from learner.nets import ensemble_linear

    x = torch.randn(3, 5, 4, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, 4, 2, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 1, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(ensemble_linear, (x, w, b))
    torch.testing.assert_close(ensemble_linear(x, w, b), torch.baddbmm(b, x, w))
    # With the activation fused in: x is overwritten by leaky_relu(x), gradients flow to the pre-activation.
    leaky = lambda x, w, b: ensemble_linear(x.clone(), w, b, 0.1)  # noqa: E731
    assert torch.autograd.gradcheck(leaky, (x, w, b))
    h = x.detach().clone()
    torch.testing.assert_close(ensemble_linear(h, w, b, 0.1), torch.baddbmm(b, F.leaky_relu(x, 0.1), w))
    torch.testing.assert_close(h, F.leaky_relu(x.detach(), 0.1))
    # Gradients only where asked: a frozen input gets none, and the others still match baddbmm's.
    xf = x.detach()
    ensemble_linear(xf, w, b).square().sum().backward()
    gw = w.grad.clone()
    w.grad = None
    torch.baddbmm(b, xf, w).square().sum().backward()
    torch.testing.assert_close(gw, w.grad)


def test_segment_returns_and_prob_left():
    model, pairs = tiny(), make_pairs(5, h=6)
    to = lambda a: torch.as_tensor(a)  # noqa: E731
    r_l = model.segment_returns(to(pairs.left.obs), to(pairs.left.actions))
    r_r = model.segment_returns(to(pairs.right.obs), to(pairs.right.actions))
    per_step = model.net(torch.cat([to(pairs.left.obs), to(pairs.left.actions)], -1).reshape(-1, 6)).view(3, 5, 6)
    torch.testing.assert_close(r_l, per_step.sum(-1))
    p = model.prob_left(to(pairs.left.obs), to(pairs.left.actions), to(pairs.right.obs), to(pairs.right.actions))
    torch.testing.assert_close(p, torch.sigmoid(r_l - r_r))
    np.testing.assert_allclose(model.member_probs(pairs), p.detach().numpy(), rtol=1e-5)
    assert (r_l.abs() <= 6).all()  # tanh output: |R| ≤ H


def test_pair_logits_mask_weights_steps():
    model, seg = tiny(), pair_tensor(make_pairs(4, h=6))
    mask = torch.zeros(4, 2, 6)
    mask[:, 0, :3] = 1
    r = model.net(seg.reshape(-1, 6)).view(3, 4, 2, 6)
    torch.testing.assert_close(model.pair_logits(seg, mask), r[:, :, 0, :3].sum(-1))


def test_predict_is_ensemble_mean_in_chunks(monkeypatch):
    import learner.reward_model as rm

    monkeypatch.setattr(rm, "_CHUNK_ROWS", 7)
    model = tiny()
    obs, act = np.random.randn(30, 4).astype(np.float32), np.random.randn(30, 2).astype(np.float32)
    ref = model.net(torch.as_tensor(np.concatenate([obs, act], 1))).mean(0).detach().numpy()
    np.testing.assert_allclose(model.predict(obs, act), ref, rtol=1e-5, atol=1e-6)


def test_fit_learns_linear_preferences():
    train, test = make_pairs(400, h=10, seed=1), make_pairs(300, h=10, seed=2)
    model = tiny(seed=0)
    before = model.accuracy(test, oracle_labels(test))
    y = oracle_labels(train)
    y[:20] = np.nan  # skipped pairs are dropped
    m = model.fit(train, y, np.random.default_rng(0), epochs=30)
    after = model.accuracy(test, oracle_labels(test))
    assert after > 0.85 and after > before + 0.2, (before, after)
    assert m["train_accuracy"] > 0.85 and 1 <= m["epochs"] <= 30 and np.isfinite(m["loss"])


def test_fit_stops_at_target_accuracy():
    pairs = make_pairs(200, h=10, seed=1)
    m = tiny(reward_target_accuracy=0.6).fit(pairs, oracle_labels(pairs), np.random.default_rng(0), epochs=50)
    assert m["epochs"] < 50 and m["train_accuracy"] > 0.6


def test_fit_extra_loss_hook_called_per_minibatch():
    pairs = make_pairs(130, h=4)
    calls = []

    def extra(step):
        calls.append((step.step, tuple(step.logits.shape), step.logits.requires_grad))
        return 0.0 * step.logits.sum()

    tiny().fit(pairs, oracle_labels(pairs), np.random.default_rng(0), extra_loss=extra, epochs=2)
    # 130 pairs / batch 64 -> 3 minibatches per epoch; members each draw their own.
    assert [c[0] for c in calls] == list(range(6))
    assert calls[0][1:] == ((3, 64), True) and calls[2][1] == (3, 2)


def test_fit_all_skipped_is_noop():
    pairs = make_pairs(5)
    m = tiny().fit(pairs, np.full(5, np.nan, np.float32), np.random.default_rng(0))
    assert m["epochs"] == 0 and math.isnan(m["train_accuracy"])


def test_accuracy_ignores_equal_and_skip():
    model, pairs = tiny(), make_pairs(50)
    p = model.member_probs(pairs).mean(0)
    y = (p > 0.5).astype(np.float32)
    assert model.accuracy(pairs, y) == 1.0
    y[:10] = 1 - y[:10]
    y[10:20] = 0.5
    y[20:25] = np.nan
    assert model.accuracy(pairs, y) == pytest.approx(25 / 35)
    assert math.isnan(model.accuracy(pairs, np.full(50, 0.5)))


def test_disagreement_and_entropy():
    model, pairs = tiny(), make_pairs(20)
    probs = model.member_probs(pairs)
    np.testing.assert_allclose(model.disagreement(pairs), probs.std(0), rtol=1e-6)
    p = probs.mean(0).astype(np.float64)
    np.testing.assert_allclose(model.entropy(pairs), -(p * np.log(p) + (1 - p) * np.log(1 - p)), rtol=1e-5)
    assert (model.entropy(pairs) <= math.log(2) + 1e-9).all()


def test_same_seed_same_model():
    pairs = make_pairs(100)
    a, b = tiny(seed=3), tiny(seed=3)
    for m in (a, b):
        m.fit(pairs, oracle_labels(pairs), np.random.default_rng(1), epochs=2)
    np.testing.assert_array_equal(a.member_probs(pairs), b.member_probs(pairs))
    assert not np.allclose(tiny(seed=4).member_probs(pairs), tiny(seed=3).member_probs(pairs))


def test_save_load_roundtrip_with_optimizer(tmp_path):
    pairs = make_pairs(100)
    y = oracle_labels(pairs)
    model = tiny(seed=2)
    model.fit(pairs, y, np.random.default_rng(0), epochs=1)
    model.save(tmp_path / "r.pt")
    loaded = RewardEnsemble.load(tmp_path / "r.pt")
    assert loaded.cfg == model.cfg and (loaded.obs_dim, loaded.act_dim) == (4, 2)
    np.testing.assert_array_equal(loaded.member_probs(pairs), model.member_probs(pairs))
    # Optimizer state came along: one more identical epoch gives identical weights.
    model.fit(pairs, y, np.random.default_rng(5), epochs=1)
    loaded.fit(pairs, y, np.random.default_rng(5), epochs=1)
    np.testing.assert_allclose(loaded.member_probs(pairs), model.member_probs(pairs), rtol=1e-6)
    with pytest.raises(ValueError):
        RewardEnsemble(5, 2, model.cfg, seed=0).load_state_dict(model.state_dict())
