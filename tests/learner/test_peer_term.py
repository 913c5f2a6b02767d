"""The peer knobs of issue 24: bounded peer CE, α warm-up and ramp, lr / (1 + α), unlabeled batch, strapper-paper."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from synthetic import make_pairs, oracle_labels

import learner.self_training as self_training
from learner.augment import PEER_EPS, peer_alpha, peer_loss, stable_bt_loss
from learner.config import PAPER_PEER, RewardConfig, RunConfig, SemiConfig, apply_overrides
from learner.reward_model import RewardEnsemble, bt_loss, pair_tensor
from learner.semi import FitData, train_reward, unlabeled_set

RCFG = RewardConfig(reward_hidden_dim=16, reward_hidden_depth=2, reward_batch_size=32, reward_lr=3e-3, reward_epochs=3)
# τ = 0.5 keeps every pseudo-label, so the student's unlabeled minibatch is full-size.
SCFG = SemiConfig(semi_crop_window=2, semi_crop_range=2, semi_mu=2, semi_threshold=0.5)
KNOBS = {"semi_peer_alpha": 0.3, "semi_peer_bounded": True, "semi_peer_warmup": 0.25, "semi_peer_ramp": 0.5,
         "semi_peer_lr_scale": True, "semi_unlabeled_batch": "labeled"}  # fmt: skip
BOUND = -math.log(PEER_EPS)  # 11.5129 nats


def _problem(n_lab=64, n_unl=160, seed=0):
    lab, unl = make_pairs(n_lab, h=10, seed=seed), make_pairs(n_unl, h=14, seed=seed + 1)
    return RewardEnsemble(4, 2, RCFG, seed=seed), lab, oracle_labels(lab), unl


@pytest.fixture
def peer_calls(monkeypatch):
    """Every call of the student's peer term: (α, unlabeled pairs U, the student's lr) per update."""
    calls, real = [], self_training.peer_extra_loss

    def spy(lab_l, lab_y, u_l, u_y, n2, lam, alpha, bounded=False):
        calls.append({"alpha": alpha, "u": u_l.shape[1], "bounded": bounded})
        return real(lab_l, lab_y, u_l, u_y, n2, lam, alpha, bounded)

    monkeypatch.setattr(self_training, "peer_extra_loss", spy)
    return calls


def test_bounded_peer_ce_stays_under_its_bound_where_the_exact_one_grows_without_limit():
    logits = torch.linspace(-100.0, 100.0, 401)
    for y in (0.0, 0.3, 1.0):
        target = torch.full_like(logits, y)
        stable, exact = stable_bt_loss(logits, target), bt_loss(logits, target, reduction="none")
        assert float(stable.max()) <= BOUND + 1e-5 and float(stable.min()) >= -math.log(1 + PEER_EPS) - 1e-6  # float32
        mid = logits.abs() <= 5  # P in [0.0067, 0.9933]: within ε / min(P, 1 - P) ≤ 1.5e-3 of the exact CE
        torch.testing.assert_close(stable[mid], exact[mid], atol=1.5e-3, rtol=0)
    one = torch.ones(3)
    wrong = torch.tensor([-20.0, -60.0, -100.0])  # P → 0 on the wrong side of y = 1
    np.testing.assert_allclose(bt_loss(wrong, one, reduction="none").numpy(), [20.0, 60.0, 100.0], rtol=1e-6)
    np.testing.assert_allclose(stable_bt_loss(wrong, one).numpy(), [BOUND] * 3, rtol=1e-4)
    assert float(stable_bt_loss(torch.tensor(0.0), torch.tensor(1.0))) == pytest.approx(math.log(2), abs=3e-5)


def test_peer_loss_bounded_on_a_hand_batch():
    logits, y, n2 = torch.tensor([[30.0, -2.0, 0.5]]), torch.tensor([[1.0, 0.0, 0.5]]), torch.tensor([[1, 2, 0]])
    # Peer labels y[n2] = [0, 0.5, 1]: pair 0 (logit 30) against 0 is 30 nats exact, the bound bounded.
    exact = (30.0 + (2.0 / 2 + math.log1p(math.exp(-2.0))) + math.log1p(math.exp(-0.5))) / 3
    assert peer_loss(logits, y, n2).item() == pytest.approx(exact, rel=1e-5)
    bounded = (BOUND + (2.0 / 2 + math.log1p(math.exp(-2.0))) + math.log1p(math.exp(-0.5))) / 3
    assert peer_loss(logits, y, n2, bounded=True).item() == pytest.approx(bounded, rel=1e-4)


def test_alpha_schedule_warmup_ramp_full():
    # 100 updates, warm-up 0.1, ramp 0.2: 0 on updates 0-9, linear on 10-29, α from 30 on.
    got = [peer_alpha(s, 100, 0.5, 0.1, 0.2) for s in (0, 9, 10, 15, 20, 29, 30, 99)]
    assert got == pytest.approx([0.0, 0.0, 0.0, 0.125, 0.25, 0.475, 0.5, 0.5], abs=1e-12)
    assert [peer_alpha(s, 100, 0.5, 0.1, 0.0) for s in (9, 10)] == [0.0, 0.5]  # warm-up, then a step
    assert [peer_alpha(s, 100, 0.5, 0.0, 0.0) for s in (0, 50)] == [0.5, 0.5]  # Eq. peerloss: α from update 0


@pytest.mark.parametrize("updates, total", [(20, 20), (None, 6)])  # None: 3 epochs × ceil(64 / 32) at most
def test_student_runs_the_alpha_schedule_over_its_updates(peer_calls, updates, total):
    model, lab, y, unl = _problem()
    cfg = replace(SCFG, semi_peer_alpha=0.4, semi_peer_warmup=0.25, semi_peer_ramp=0.5)
    m = train_reward("strapper", model, lab, y, unl, cfg, np.random.default_rng(0), updates=updates)
    ran = m["iterations"][0]["updates"]
    assert [c["alpha"] for c in peer_calls] == pytest.approx([peer_alpha(s, total, 0.4, 0.25, 0.5) for s in range(ran)])
    if updates is not None:  # 5 updates at 0, 10 ramping by 0.04, then 0.4
        assert [c["alpha"] for c in peer_calls] == pytest.approx([0.0] * 5 + [0.04 * k for k in range(10)] + [0.4] * 5)


def test_lr_is_divided_by_one_plus_alpha_and_restored_after_the_fit(monkeypatch):
    model, lab, y, unl = _problem()
    lrs = []
    real = self_training.peer_extra_loss  # the spy: read the lr fit's optimizer.step is about to use
    monkeypatch.setattr(self_training, "peer_extra_loss",
                        lambda *a: lrs.append(model.optimizer.param_groups[0]["lr"]) or real(*a))  # fmt: skip
    cfg = replace(SCFG, semi_peer_alpha=1.0, semi_peer_warmup=0.25, semi_peer_ramp=0.5, semi_peer_lr_scale=True)
    train_reward("strapper", model, lab, y, unl, cfg, np.random.default_rng(0), updates=20)
    alphas = [peer_alpha(s, 20, 1.0, 0.25, 0.5) for s in range(20)]
    assert lrs == pytest.approx([3e-3 / (1 + a) for a in alphas]) and lrs[0] == 3e-3 and lrs[-1] == 1.5e-3
    assert model.optimizer.param_groups[0]["lr"] == 3e-3  # the next fit (the loop's next session) starts at reward_lr
    lrs.clear()
    train_reward("strapper", _problem()[0], lab, y, unl, replace(cfg, semi_peer_lr_scale=False),
                 np.random.default_rng(0), updates=20)  # fmt: skip
    assert lrs == [3e-3] * 20


def test_labeled_unlabeled_batch_follows_the_labeled_minibatch(peer_calls):
    model, lab, y, unl = _problem(n_lab=10)
    for mode, per_batch in (("fixed", 2 * 32), ("labeled", 2 * 10)):  # μ = 2; batch 32; 10 labels
        cfg = replace(SCFG, semi_unlabeled_batch=mode)
        data = FitData(lab, y, pair_tensor(unl), np.full(len(unl), np.nan), 0, 5)
        assert unlabeled_set(model, data, cfg, np.random.default_rng(0)).b == per_batch
        peer_calls.clear()
        train_reward("strapper", _problem(n_lab=10)[0], lab, y, unl, cfg, np.random.default_rng(0), updates=5)
        assert [c["u"] for c in peer_calls] == [per_batch] * 5
    # From reward_batch_size labels on, both draw μ × batch.
    model, lab, y, unl = _problem(n_lab=64)
    data = FitData(lab, y, pair_tensor(unl), np.full(len(unl), np.nan), 0, 5)
    assert unlabeled_set(model, data, replace(SCFG, semi_unlabeled_batch="labeled"), np.random.default_rng(0)).b == 64


def test_strapper_paper_ignores_the_knobs_and_strapper_reads_them(peer_calls):
    def probs(method, cfg):
        model, lab, y, unl = _problem(n_lab=20, seed=2)
        m = train_reward(method, model, lab, y, unl, cfg, np.random.default_rng(3), updates=12)
        return model.member_probs(unl), m["loss"]

    literal, literal_loss = probs("strapper", replace(SCFG, **PAPER_PEER))
    peer_calls.clear()
    paper, paper_loss = probs("strapper-paper", replace(SCFG, **KNOBS))
    assert {(c["alpha"], c["u"], c["bounded"]) for c in peer_calls} == {(1.0, 64, False)}
    np.testing.assert_array_equal(paper, literal)
    assert paper_loss == literal_loss
    tuned, _ = probs("strapper", replace(SCFG, **KNOBS))
    assert np.abs(tuned - literal).max() > 1e-3
    # strapper's default α is the validation pools' 0.1 (issue 24); every other peer knob sits at the literal form.
    assert replace(SCFG, **PAPER_PEER) == replace(SCFG, semi_peer_alpha=1.0) and SCFG.semi_peer_alpha == 0.1


def test_set_reaches_the_knobs_and_refuses_bad_values():
    cfg = apply_overrides(RunConfig(), ["semi_peer_bounded=true", "semi_peer_warmup=0.1", "semi_peer_ramp=0.2",
                                        "semi.semi_peer_lr_scale=yes", "semi_unlabeled_batch=labeled"])  # fmt: skip
    s = cfg.semi
    assert (s.semi_peer_bounded, s.semi_peer_warmup, s.semi_peer_ramp, s.semi_peer_lr_scale,
            s.semi_unlabeled_batch) == (True, 0.1, 0.2, True, "labeled")  # fmt: skip
    assert apply_overrides(RunConfig(), ["semi_peer_bounded=off"]).semi.semi_peer_bounded is False
    with pytest.raises(ValueError, match="semi_unlabeled_batch must be one of fixed, labeled"):
        apply_overrides(RunConfig(), ["semi_unlabeled_batch=half"])
    with pytest.raises(ValueError, match="summing to ≤ 1"):
        SemiConfig(semi_peer_warmup=0.6, semi_peer_ramp=0.5)
    with pytest.raises(ValueError, match="expected a boolean"):
        apply_overrides(RunConfig(), ["semi_peer_bounded=maybe"])
