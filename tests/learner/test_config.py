"""Presets and --set overrides."""

import pytest

from learner.config import apply_overrides, preset


def test_paper_preset_matches_table_hyper():
    walker = preset("paper", "walker_walk")
    assert (walker.sac.hidden_dim, walker.sac.hidden_depth, walker.sac.batch_size) == (1024, 2, 1024)
    assert walker.sac.lr == 5e-4 and walker.loop.feedback_every == 20_000
    assert preset("paper", "quadruped_walk").loop.feedback_every == 30_000
    assert preset("paper", "quadruped_walk").sac.lr == 1e-4
    mw = preset("paper", "button-press")
    assert (mw.sac.hidden_dim, mw.sac.hidden_depth, mw.sac.batch_size, mw.sac.lr) == (256, 3, 512, 3e-4)
    assert mw.loop.feedback_every == 5000
    for cfg in (walker, mw):
        assert cfg.sac.tau == 0.005 and cfg.sac.gamma == 0.99 and cfg.sac.init_temperature == 0.1
        assert cfg.sac.critic_target_update_every == 2 and cfg.loop.segment_length == 50
        assert cfg.loop.unsup_steps == 10_000 and cfg.reward.reward_ensemble_size == 3


def test_cpu_preset_spends_the_budget_within_50k_steps():
    loop = preset("cpu", "walker_walk").loop
    start = loop.seed_steps + loop.unsup_steps
    sessions = -(-loop.budget // loop.queries_per_session)
    assert start + (sessions - 1) * loop.feedback_every < loop.steps


def test_overrides_reach_every_section_and_parse_types():
    cfg = apply_overrides(preset("cpu", "walker_walk"),
                          ["unsup_steps=500", "hidden_dim=64", "reward_lr=0.001", "sac.learnable_temperature=false",
                           "betas=0.8,0.9"])
    assert cfg.loop.unsup_steps == 500 and cfg.sac.hidden_dim == 64 and cfg.reward.reward_lr == 0.001
    assert cfg.sac.learnable_temperature is False and cfg.sac.betas == (0.8, 0.9)


@pytest.mark.parametrize("bad, message", [
    ("nosuchfield=1", "unknown config field 'nosuchfield'"),
    ("unsup_steps", "expects KEY=VALUE"),
    ("unsup_steps=lots", "--set unsup_steps"),
    ("sac.learnable_temperature=maybe", "expected a boolean"),
])
def test_bad_overrides_are_clear_errors(bad, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(preset("cpu", "walker_walk"), [bad])


def test_unknown_preset_and_env():
    with pytest.raises(ValueError, match="unknown preset"):
        preset("gpu", "walker_walk")
    with pytest.raises(ValueError, match="unknown env"):
        preset("cpu", "hopper_hop")


def test_light_name_lists_match_the_registries():
    from learner.envs import ENVS
    from learner.loop import METHODS as LOOP
    from learner.names import ENV_NAMES, LOOP_METHODS
    from learner.semi import METHODS

    assert ENV_NAMES == tuple(ENVS)
    assert LOOP_METHODS == LOOP and set(LOOP_METHODS) == set(METHODS) | {"sac"}


def test_cpu_preset_learns_rewards_with_the_nets_its_schedule_was_chosen_with():
    from learner.bench.reward import BenchConfig

    for env in ("walker_walk", "button-press"):
        cfg = preset("cpu", env)
        bench = BenchConfig()
        for key in ("reward_hidden_dim", "reward_hidden_depth", "reward_batch_size", "reward_ensemble_size"):
            assert getattr(cfg.reward, key) == getattr(bench.reward, key)
        assert cfg.semi.semi_mu == bench.semi.semi_mu == 1
        assert (cfg.reward.reward_updates, cfg.reward.reward_update_epochs) == {
            "walker_walk": (800, 200.0), "button-press": (800, 100.0)}[env]
    paper = preset("paper", "walker_walk")
    assert (paper.reward.reward_hidden_dim, paper.reward.reward_hidden_depth, paper.reward.reward_batch_size) == (
        256, 3, 128)
