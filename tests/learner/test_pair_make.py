"""Pairs made from rollouts: a state from the file redraws the rollout's frame; the three sources."""

import numpy as np
import pytest
import torch

from learner.envs import ENVS, make_env
from learner.pair_files import read_pair_file, write_pair_file
from learner.pair_make import MakeConfig, make_pairs
from tests.learner.test_loop import tiny

SIZE = 48  # frame side in pixels: enough to see an object move, cheap on software GL


def first_segment(recs):
    """The side that holds the first segment of episode 0 (it starts at the episode's reset)."""
    for rec in recs:
        for name in ("left", "right"):
            m = rec.extra["meta"][name]
            if m["episode"] == 0 and m["start"] == 0:
                return getattr(rec, name), m
    raise AssertionError("no segment starts episode 0")


@pytest.mark.parametrize("env_name", ["walker_walk", "button-press"])
def test_a_state_from_the_file_redraws_the_rollouts_frame(tmp_path, env_name):
    path = tmp_path / "p.jsonl.gz"
    write_pair_file(path, make_pairs(MakeConfig(env_name, "random", pairs=2, seed=3, segment_length=8)))
    side, meta = first_segment(list(read_pair_file(path, require_states=True)))
    # The rollout again, from the seeds in meta and the file's actions: its live states, observations, frames.
    metaworld = ENVS[env_name].family == "metaworld"
    live = make_env(env_name, seed=meta["env_seed"] if metaworld else 3)
    obs = live.reset() if metaworld else live.reset(seed=meta["reset_seed"])
    frames = []
    for t in range(8):
        np.testing.assert_array_equal(live.physics_state(), side.states[t])
        np.testing.assert_array_equal(obs, side.observations[t])
        frames.append(live.render(live.physics_state(), SIZE, SIZE)[0])
        step = live.step(side.actions[t])
        assert np.float32(step.reward) == side.true_rewards[t]
        obs = step.obs
    # A fresh env, built with another seed (Meta-World: another goal), draws the same pixels from the file.
    fresh = make_env(env_name, seed=12345)
    if metaworld:
        assert not np.array_equal(fresh.render(side.states, SIZE, SIZE), np.stack(frames))  # without the scene
    np.testing.assert_array_equal(fresh.render(side.states, SIZE, SIZE, scene=side.scene), np.stack(frames))
    live.close()
    fresh.close()


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high:UserWarning")
def test_scripted_is_meta_worlds_policy_and_dm_control_has_none(tmp_path):
    (rec,) = make_pairs(MakeConfig("button-press", "scripted", pairs=1, seed=0, segment_length=10))
    from metaworld.policies import ENV_POLICY_MAP

    policy = ENV_POLICY_MAP["button-press-v3"]()
    for side in (rec.left, rec.right):
        want = np.clip([policy.get_action(o.astype(np.float64)) for o in side.observations], -1, 1)
        np.testing.assert_allclose(side.actions, want, atol=1e-6)
    assert rec.extra["meta"]["source"] == "scripted:button-press-v3"
    with pytest.raises(ValueError, match="no scripted policy for walker_walk: DeepMind Control ships none"):
        list(make_pairs(MakeConfig("walker_walk", "scripted", pairs=1)))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real learner checkpoint of a tiny walker run (saved before training: its actor's initial weights)."""
    from learner import loop_state
    from learner.loop import Learner

    learner = Learner(tiny(env="walker_walk"))
    root = tmp_path_factory.mktemp("run")
    folder = loop_state.save(learner, root)
    return root, folder, learner.agent.actor


def test_a_checkpoints_actor_acts_deterministically(checkpoint):
    root, folder, actor = checkpoint
    cfg = MakeConfig("walker_walk", f"checkpoint:{root}", pairs=1, seed=0, segment_length=6)
    (rec,) = make_pairs(cfg)
    with torch.no_grad():
        want, _ = actor(torch.as_tensor(rec.left.observations), deterministic=True)
    np.testing.assert_allclose(rec.left.actions, want.numpy(), atol=1e-6)
    (again,) = make_pairs(MakeConfig("walker_walk", f"checkpoint:{folder}", pairs=1, seed=0, segment_length=6))
    np.testing.assert_array_equal(again.right.actions, rec.right.actions)  # the folder itself or its parent
    assert rec.extra["meta"]["source"] == f"checkpoint:{folder.name}"
    random_ids = {r.pair_id for r in make_pairs(MakeConfig("walker_walk", "random", pairs=1, segment_length=6))}
    assert rec.pair_id not in random_ids  # the actor's weights are part of the id


@pytest.mark.parametrize("source,why", [
    ("checkpoint:{root}", "holds an actor for 'walker_walk', not 'cartpole_swingup'"),
    ("checkpoint:/nowhere", "/nowhere is neither a checkpoint folder nor a folder holding one"),
    ("checkpoint:", "checkpoint needs a path"),
    ("run:abc", "unknown source 'run:abc'; use random, scripted or checkpoint:PATH (run:ID cuts"),
    ("random:3", "source random takes no argument"),
])  # fmt: skip
def test_bad_sources_say_why(checkpoint, source, why):
    with pytest.raises((ValueError, FileNotFoundError), match=why.format(root=".*").replace("(", r"\(")):
        list(make_pairs(MakeConfig("cartpole_swingup", source.format(root=checkpoint[0]), pairs=1)))


@pytest.mark.parametrize("field,value,why", [
    ("pairs", 0, "pairs must be in 1..1,000,000"),
    ("segment_length", 501, "segment_length must be in 1..500 for button-press"),
    ("seed", -1, "seed must be in 0..2147483647"),
    ("env", "walker_run", "unknown env 'walker_run'"),
])  # fmt: skip
def test_config_ranges(field, value, why):
    args = {"env": "button-press", "pairs": 1, **{field: value}}
    with pytest.raises(ValueError, match=why):
        MakeConfig(**args)
