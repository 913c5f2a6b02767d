"""Semi-supervised reward learning: augmentations, peer term, thresholds, teacher -> student handover."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from synthetic import make_pairs, oracle_labels

import learner.augment as augment
import learner.self_training as self_training
import learner.semi as semi
from learner.config import RewardConfig, SemiConfig
from learner.reward_model import RewardEnsemble, pair_tensor
from learner.semi import (
    METHODS,
    amplitude_scale,
    center_mask,
    crop_mask,
    crop_params,
    pair_truth,
    peer_extra_loss,
    peer_loss,
    pseudo_targets,
    train_reward,
    unlabeled_ratio_for,
)
from learner.types import PairBatch, SegmentBatch

RCFG = RewardConfig(reward_hidden_dim=16, reward_hidden_depth=2, reward_batch_size=32, reward_lr=3e-3, reward_epochs=3)
SCFG = SemiConfig(semi_crop_window=2, semi_crop_range=2, semi_mu=2, semi_threshold=0.9)


def _ell(logit, y):
    s = 1 / (1 + math.exp(-logit))
    return -(y * math.log(s) + (1 - y) * math.log(1 - s))


def _problem(n_lab=64, n_unl=160, h=10, seed=0):
    lab, unl = make_pairs(n_lab, h=h, seed=seed), make_pairs(n_unl, h=h + 4, seed=seed + 1)
    return RewardEnsemble(4, 2, RCFG, seed=seed), lab, oracle_labels(lab), unl


def test_unlabeled_ratio_rule():
    assert unlabeled_ratio_for(100) == 10 and unlabeled_ratio_for(999) == 10
    assert unlabeled_ratio_for(1000) == 100 and unlabeled_ratio_for(10000) == 100
    assert SemiConfig().unlabeled_ratio == 10


def test_peer_term_value_and_sign():
    logits = torch.tensor([[1.0, -2.0, 0.5]])
    y = torch.tensor([[1.0, 0.0, 0.5]])
    n2 = torch.tensor([[1, 2, 0]])  # peer labels: y[1]=0, y[2]=0.5, y[0]=1
    peer = (_ell(1.0, 0.0) + _ell(-2.0, 0.5) + _ell(0.5, 1.0)) / 3
    assert peer_loss(logits, y, n2).item() == pytest.approx(peer, rel=1e-6)
    # Two members: per-member means are summed.
    two = peer_loss(logits.repeat(2, 1), y.repeat(2, 1), n2.repeat(2, 1))
    assert two.item() == pytest.approx(2 * peer, rel=1e-6)


def test_eq_peerloss_on_hand_computed_batch():
    # Labeled (1.0 -> y=1), (-2.0 -> y=0); unlabeled (0.5 -> y^k=0.8), (0.0 -> y^k=0.1); mixed order
    # [l0, l1, u0, u1]; peer n2 = [2, 3, 0, 1] pairs each logit with another sample's label.
    lab_l, lab_y = torch.tensor([[1.0, -2.0]]), torch.tensor([[1.0, 0.0]])
    u_l, u_y = torch.tensor([[0.5, 0.0]]), torch.tensor([[0.8, 0.1]])
    n2 = torch.tensor([[2, 3, 0, 1]])
    lam, alpha = 0.7, 0.3
    ce_lab = (_ell(1.0, 1.0) + _ell(-2.0, 0.0)) / 2
    ce_unl = (_ell(0.5, 0.8) + _ell(0.0, 0.1)) / 2
    peer = (_ell(1.0, 0.8) + _ell(-2.0, 0.1) + _ell(0.5, 1.0) + _ell(0.0, 0.0)) / 4
    extra = peer_extra_loss(lab_l, lab_y, u_l, u_y, n2, lam, alpha)
    # fit adds the labeled term; the hook adds λ·unlabeled MINUS α·peer (Eq. peerloss).
    assert (ce_lab + extra.item()) == pytest.approx(ce_lab + lam * ce_unl - alpha * peer, rel=1e-6)
    assert extra.item() < lam * ce_unl
    no_peer = peer_extra_loss(lab_l, lab_y, u_l, u_y, n2, lam, 0.0).item()
    assert no_peer == pytest.approx(lam * ce_unl, rel=1e-6)
    # No confident pseudo-label: the peer term runs over the labeled pairs alone.
    only_lab = peer_extra_loss(lab_l, lab_y, u_l[:, :0], u_y[:, :0], torch.tensor([[1, 0]]), lam, alpha)
    assert only_lab.item() == pytest.approx(-alpha * (_ell(1.0, 0.0) + _ell(-2.0, 1.0)) / 2, rel=1e-6)


def test_peer_term_pushes_predictions_confident():
    # One pair seen with both peer labels: -peer = -(ℓ(l,1) + ℓ(l,0))/2 has gradient -(σ(l) - 0.5),
    # so descent moves a P=0.6 prediction further from 0.5 (the paper's "confident prediction").
    logit = torch.tensor(0.4, requires_grad=True)
    (-peer_loss(logit.expand(1, 2), torch.tensor([[1.0, 0.0]]), torch.tensor([[0, 1]]))).backward()
    assert logit.grad.item() == pytest.approx(-(1 / (1 + math.exp(-0.4)) - 0.5), rel=1e-5)
    assert logit.grad.item() < 0


def test_pseudo_targets_threshold_drops_low_confidence():
    p = torch.tensor([0.999, 0.5, 0.001, 0.9, 0.95, 0.02])
    target, keep = pseudo_targets(p, 0.95)
    np.testing.assert_array_equal(target.numpy(), [1, 0, 0, 1, 1, 0])
    np.testing.assert_array_equal(keep.numpy(), [1, 0, 1, 0, 1, 1])


def test_crop_params_aligned_and_inside():
    cfg, s = SemiConfig(semi_crop_window=5, semi_crop_range=5, semi_crop_aligned=False), 60
    starts, lengths = crop_params((3, 500), s, cfg, np.random.default_rng(0))
    assert starts.shape == (3, 500, 2) and lengths.shape == (3, 500)
    assert lengths.min() == 45 and lengths.max() == 55  # SURF: H ± c around the core H = S - 2w
    assert (starts >= 0).all() and (starts + lengths[..., None] <= s).all()
    assert (starts[..., 0] != starts[..., 1]).any()  # independent shifts per side
    mask = crop_mask(starts, lengths, s)  # (3, 500, 2, S)
    sums = mask.sum(-1).numpy()
    np.testing.assert_array_equal(sums[..., 0], lengths)
    np.testing.assert_array_equal(sums[..., 1], lengths)  # both segments keep the same length
    first = mask.argmax(-1).numpy()
    np.testing.assert_array_equal(first, starts)  # contiguous window starting at `start`


def test_crop_short_segments_clip_to_length():
    starts, lengths = crop_params(
        (1000,), 6, SemiConfig(semi_crop_window=5, semi_crop_range=5), np.random.default_rng(1)
    )
    assert lengths.min() >= 1 and lengths.max() <= 6 and (starts + lengths[:, None] <= 6).all()


def test_center_mask():
    np.testing.assert_array_equal(center_mask(14, SCFG).numpy(), [0, 0] + [1] * 10 + [0, 0])


def test_amplitude_scaling_range_and_scope():
    seg = pair_tensor(make_pairs(400, h=6))  # (N, 2, H, 4 + 2)
    out = amplitude_scale(seg, 4, SemiConfig(), np.random.default_rng(0))
    ratio = (out[..., :4] / seg[..., :4]).numpy()  # (N, 2, H, 4)
    assert ratio.min() >= 0.995 - 1e-6 and ratio.max() <= 1.005 + 1e-6
    assert ratio.max() - ratio.min() > 0.008  # the range is actually used
    np.testing.assert_allclose(ratio, ratio[:, :, :1, :1].repeat(6, 2).repeat(4, 3), rtol=1e-5)  # one z per segment
    torch.testing.assert_close(out[..., 4:], seg[..., 4:])  # actions untouched


def test_unknown_method_lists_valid():
    model, lab, y, unl = _problem()
    with pytest.raises(ValueError, match="cr, fixmatch, ns, pebble, pl, strapper, strapper-paper, surf"):
        train_reward("mixmatch", model, lab, y, unl, SCFG, np.random.default_rng(0))


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_and_reports(method):
    model, lab, y, unl = _problem()
    test = make_pairs(200, h=10, seed=9)
    before = model.accuracy(test, oracle_labels(test))
    m = train_reward(method, model, lab, y, unl, SCFG, np.random.default_rng(0))
    assert m["method"] == method and np.isfinite(m["loss"]) and m["epochs"] >= 1
    assert m["confidence_hist"].shape == (10,) and m["confidence_bins"].shape == (11,)
    assert m["confidence_hist"].sum() == m["pseudo_label_candidates"]
    assert 0 <= m["pseudo_labels"] <= m["pseudo_label_candidates"]
    if method != "pebble":
        assert m["pseudo_label_candidates"] > 0
    assert model.accuracy(test, oracle_labels(test)) > max(0.6, before)


def test_self_training_keeps_only_confident_pseudo_labels(monkeypatch):
    model, lab, y, unl = _problem(n_unl=6)
    fake = np.array([0.999, 0.5, 0.001, 0.9, 0.995, 0.7], np.float32)
    seen = []

    def fake_label(teacher, useg, cfg, rng, augment_views, margin=0):
        return fake, np.maximum(fake, 1 - fake)

    orig = semi.bt_loss

    def spy_bt(logits, y, reduction="mean"):
        seen.append(y.detach().clone())
        return orig(logits, y, reduction)

    monkeypatch.setattr(self_training, "pseudo_label", fake_label)
    monkeypatch.setattr(semi, "bt_loss", spy_bt)
    monkeypatch.setattr(augment, "bt_loss", spy_bt)  # the unlabeled term is computed in learner.augment
    m = train_reward("strapper", model, lab, y, unl, replace(SCFG, semi_threshold=0.99), np.random.default_rng(0))
    assert m["iterations"][0]["pseudo_labels"] == 3 and m["pseudo_labels"] == 3
    # Unlabeled targets that reach the loss are the soft labels of the kept pairs only.
    soft = {round(float(v), 3) for t in seen for v in t.flatten()} - {0.0, 1.0}
    assert soft <= {0.999, 0.001, 0.995} and soft


def test_teacher_to_student_handover(monkeypatch):
    calls = []
    real = self_training.pseudo_label

    def spy(teacher, useg, cfg, rng, augment_views, margin=0):
        calls.append((id(teacher), semi.checksum(teacher), augment_views))
        return real(teacher, useg, cfg, rng, augment_views, margin)

    monkeypatch.setattr(self_training, "pseudo_label", spy)
    for reinit in (False, True):
        calls.clear()
        model, lab, y, unl = _problem()
        cfg = replace(SCFG, semi_iterations=3, semi_student_reinit=reinit, semi_threshold=0.6)
        m = train_reward("strapper", model, lab, y, unl, cfg, np.random.default_rng(0))
        rounds = m["iterations"]
        assert len(calls) == 3 and len(rounds) == 3 and all(c[2] for c in calls)  # strapper: augmented
        for k in range(2):
            assert calls[k + 1][1] == pytest.approx(rounds[k]["student_checksum"])  # teacher k+1 = student k
            assert rounds[k]["student_checksum"] != pytest.approx(rounds[k]["teacher_checksum"])
            assert (calls[k + 1][0] != calls[k][0]) == reinit
        assert semi.checksum(model) == pytest.approx(rounds[-1]["student_checksum"])  # caller gets the last student


def test_noisy_student_teacher_sees_clean_pairs(monkeypatch):
    flags = []
    real = self_training.pseudo_label
    monkeypatch.setattr(
        self_training, "pseudo_label", lambda t, u, c, r, augment_views, margin=0: flags.append(augment_views)
        or real(t, u, c, r, augment_views, margin),
    )
    model, lab, y, unl = _problem()
    train_reward("ns", model, lab, y, unl, SCFG, np.random.default_rng(0))
    assert flags == [False]


def test_pseudo_label_soft_and_augmented():
    model, _, _, unl = _problem()
    useg = pair_tensor(unl)
    p, conf = semi.pseudo_label(model, useg, SCFG, np.random.default_rng(0), augment_views=False)
    # Clean: the uncropped core [w, S - w) of each segment.
    np.testing.assert_allclose(p, model.member_probs(useg, center_mask(useg.shape[2], SCFG)).mean(0), rtol=1e-5)
    np.testing.assert_allclose(conf, np.maximum(p, 1 - p))
    pa, _ = semi.pseudo_label(model, useg, SCFG, np.random.default_rng(0), augment_views=True)
    assert not np.allclose(pa, p) and np.abs(pa - p).max() < 0.5


def test_same_seed_same_result():
    outs = []
    for _ in range(2):
        model, lab, y, unl = _problem(seed=3)
        train_reward("strapper", model, lab, y, unl, SCFG, np.random.default_rng(4))
        outs.append(model.member_probs(unl))
    np.testing.assert_array_equal(outs[0], outs[1])


@pytest.mark.parametrize("method", ["surf", "strapper"])
def test_no_unlabeled_pairs_falls_back_to_labels(method):
    model, lab, y, _ = _problem()
    m = train_reward(method, model, lab, y, None, SCFG, np.random.default_rng(0))
    assert m["pseudo_labels"] == 0 and np.isfinite(m["loss"])


def test_strapper_accounts_distinct_kept_pairs_and_their_accuracy(monkeypatch):
    model, lab, y, unl = _problem(n_unl=6)
    fake = np.array([0.999, 0.5, 0.001, 0.9, 0.995, 0.7], np.float32)
    monkeypatch.setattr(self_training, "pseudo_label", lambda *a, **k: (fake, np.maximum(fake, 1 - fake)))
    m = train_reward("strapper", model, lab, y, unl, replace(SCFG, semi_threshold=0.99), np.random.default_rng(0))
    truth = pair_truth(unl)  # (6,) from the pairs' true rewards
    kept = np.array([0, 2, 4])
    expected = np.mean((fake[kept] > 0.5) == truth[kept])
    assert m["pseudo_labels"] == 3 and m["pseudo_label_candidates"] == 6
    assert m["pseudo_label_accuracy"] == pytest.approx(expected)
    assert m["iterations"][0]["pseudo_label_accuracy"] == pytest.approx(expected)


def test_pair_truth_reads_the_labeled_window_only():
    pairs = make_pairs(50, h=14, seed=2)
    inner = pair_truth(pairs, margin=2)
    np.testing.assert_array_equal(inner, oracle_labels(pairs.window(2)))
    assert not np.array_equal(inner, pair_truth(pairs))  # the margins change some answers
    tie = pairs.take(np.array([0]))
    tie = PairBatch(tie.left, tie.left)  # (NamedTuple._replace trips over PairBatch.__len__)
    assert np.isnan(pair_truth(tie)[0])


@pytest.mark.parametrize("method", ["pl", "surf", "fixmatch"])
def test_online_pseudo_labels_count_distinct_pairs(method):
    model, lab, y, unl = _problem(n_unl=40)
    # τ = 0.5 keeps every draw; 30 updates of 64 draws per member cover all 40 pairs many times over.
    m = train_reward(method, model, lab, y, unl, replace(SCFG, semi_threshold=0.5), np.random.default_rng(0),
                     updates=30)  # fmt: skip
    assert m["pseudo_labels"] == 40 and m["updates"] == 30
    assert 0.0 <= m["pseudo_label_accuracy"] <= 1.0
    strict = train_reward(method, _problem(n_unl=40)[0], lab, y, unl, replace(SCFG, semi_threshold=1.0),
                          np.random.default_rng(0), updates=30)  # fmt: skip
    assert strict["pseudo_labels"] == 0 and math.isnan(strict["pseudo_label_accuracy"])


def test_no_crop_methods_never_read_the_margins():
    # Labels are about [m, S - m): a method without crops must train the same whatever the margins hold.
    outs = []
    for noise in (0.0, 5.0):
        model, lab, y, _ = _problem(h=14)
        obs = lab.left.obs.copy()
        obs[:, :2] += noise
        obs[:, -2:] -= noise
        lab = PairBatch(SegmentBatch(obs, *lab.left[1:]), lab.right)
        train_reward("pebble", model, lab, y, None, SCFG, np.random.default_rng(0), margin=2, updates=10)
        outs.append(semi.checksum(model))
    assert outs[0] == pytest.approx(outs[1], rel=1e-12)


def test_crop_margin_and_aligned_starts():
    cfg = SemiConfig(semi_crop_window=5, semi_crop_range=5, semi_crop_aligned=False)
    starts, lengths = crop_params((2000,), 60, cfg, np.random.default_rng(0), margin=5)
    assert lengths.min() == 45 and lengths.max() == 55 and (starts + lengths[:, None] <= 60).all()
    covered = crop_mask(starts, lengths, 60).numpy()[:, 0]  # (N, S) left side
    # SURF-sized crops keep most of the labeled window [5, 55) and often its last step (issue 11: 94 %, 60 %).
    assert covered[:, 5:55].mean() > 0.9 and 0.5 < covered[:, 54].mean() < 0.7
    aligned, _ = crop_params((2000,), 60, SemiConfig(), np.random.default_rng(0), margin=5)
    np.testing.assert_array_equal(aligned[:, 0], aligned[:, 1])  # the default: one start per pair


def test_fit_runs_exactly_the_given_updates():
    model, lab, y, _ = _problem()
    steps = []
    m = model.fit(lab, y, np.random.default_rng(0), updates=7, on_update=steps.append)
    assert m["updates"] == 7 and steps == list(range(1, 8)) and m["epochs"] == 4  # 64 labels, batch 32
    assert m["train_accuracy"] == pytest.approx(model.accuracy(lab, y))
