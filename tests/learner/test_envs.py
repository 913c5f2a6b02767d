"""Every named env resets, steps and renders; rendering replays stored states faithfully."""

import numpy as np
import pytest

from learner.envs import ENV_NAMES, RenderOptions, make_env


@pytest.fixture(scope="module")
def envs():
    made = {}
    yield lambda name: made.setdefault(name, make_env(name, seed=0))
    for env in made.values():
        env.close()


@pytest.mark.parametrize("name", ENV_NAMES)
def test_every_env_resets_and_steps(envs, name):
    env = envs(name)
    obs = env.reset(seed=3)
    assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32
    total = 0.0
    for t in range(20):
        step = env.step(np.random.default_rng(t).uniform(-1, 1, env.act_dim))
        assert step.obs.shape == (env.obs_dim,) and np.all(np.isfinite(step.obs))
        assert np.isfinite(step.reward)
        total += step.reward
        assert not step.truncated
    assert env.physics_state().shape == (env.state_dim,)
    assert env.episode_length == (500 if env.info.family == "metaworld" else 1000)


@pytest.mark.parametrize("name", ["cartpole_swingup", "button-press"])
def test_reset_seed_is_repeatable(envs, name):
    env = envs(name)
    a = env.reset(seed=7)
    env.step(np.ones(env.act_dim))
    b = env.reset(seed=7)
    np.testing.assert_array_equal(a, b)


def test_episode_truncates_at_its_length():
    env = make_env("cartpole_swingup", seed=0)
    env.reset(seed=0)
    flags = [env.step(np.zeros(env.act_dim)).truncated for _ in range(env.episode_length)]
    assert not any(flags[:-1]) and flags[-1]


def test_unknown_env_names_the_choices():
    with pytest.raises(ValueError, match="walker_walk"):
        make_env("walker_run")


def _rollout_states(env, n):
    env.reset(seed=0)
    states = []
    for t in range(n):
        states.append(env.physics_state())
        env.step(np.random.default_rng(t).uniform(-1, 1, env.act_dim))
    return np.array(states)


@pytest.mark.parametrize("name", ["walker_walk", "button-press"])
def test_render_replays_states_non_blank_and_moving(envs, name):
    env = envs(name)
    states = _rollout_states(env, 30)
    frames = env.render(states[::10], width=96, height=64)
    assert frames.shape == (3, 64, 96, 3) and frames.dtype == np.uint8
    assert frames.std() > 10  # not a blank frame
    # The same state renders the same picture; different states differ.
    again = env.render(states[:1], width=96, height=64)
    np.testing.assert_array_equal(frames[0], again[0])
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5


def test_render_leaves_the_live_simulation_alone(envs):
    env = envs("walker_walk")
    states = _rollout_states(env, 10)
    before = env.physics_state()
    env.render(states[:2], width=32, height=32)
    np.testing.assert_array_equal(before, env.physics_state())


def test_dmc_render_matches_dm_control_own_renderer(envs):
    """dm_control's physics.render is the reference orientation for its tasks."""
    env = envs("quadruped_walk")
    states = _rollout_states(env, 5)
    # dm_control renders with shadows and reflections on; match it.
    full = RenderOptions(shadows=True, reflections=True)
    ours = env.render(states[-1:], width=96, height=80, options=full)[0].astype(int)
    # Our private MjData replays the state; dm_control renders the live physics, now at the next step,
    # so put the live physics back at the replayed state first.
    physics = env._env.physics
    with physics.reset_context():
        m = physics.model
        physics.set_state(states[-1][1 : 1 + m.nq + m.nv + m.na])  # after time: qpos, qvel, act
    theirs = physics.render(height=80, width=96, camera_id=env.info.camera).astype(int)
    assert np.abs(ours - theirs).mean() < 3
    assert np.abs(ours - theirs[::-1]).mean() > 10  # an upside-down frame would fail


def test_metaworld_render_right_way_up(envs):
    """The brown wooden table top sits in the lower part of the frame, the grey room above."""
    env = envs("button-press")
    frame = env.render(_rollout_states(env, 1), width=128, height=128)[0].astype(float)

    def brown(x):
        r, g, b = x[..., 0], x[..., 1], x[..., 2]
        return ((r > g + 15) & (g > b + 5)).mean()

    assert brown(frame[-40:]) > brown(frame[:40]) + 0.1


def test_render_options_change_the_picture(envs):
    env = envs("walker_walk")
    s = _rollout_states(env, 1)
    plain = env.render(s, 64, 64, RenderOptions(shadows=False, reflections=False))
    fancy = env.render(s, 64, 64, RenderOptions(shadows=True, reflections=True))
    assert np.abs(plain.astype(int) - fancy.astype(int)).sum() > 0


MODEL_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat", "geom_pos", "geom_quat", "geom_size", "geom_rgba",
                "site_rgba", "body_mass", "cam_pos", "light_pos", "jnt_range", "qpos0", "eq_data")  # fmt: skip


@pytest.mark.parametrize("name", ENV_NAMES)
def test_the_scene_is_everything_a_seed_changes_in_the_model(name):
    """docs/pair-files.md: a state plus the scene redraws a frame; nothing else in the model moves by seed."""
    a, b = make_env(name, seed=3), make_env(name, seed=11)
    (ma, _), (mb, _) = a._model_data(), b._model_data()
    moved = set()
    for field in MODEL_FIELDS:
        x, y = getattr(ma, field), getattr(mb, field)
        if x.size == 0:
            continue
        rows = np.flatnonzero(~np.isclose(x, y).reshape(len(x), -1).all(1))
        kind = {"jnt": "joint", "qpos0": None, "eq": "eq"}.get(field.split("_")[0], field.split("_")[0])
        moved |= {(field, getattr(ma, kind)(int(r)).name if kind else int(r)) for r in rows}
    declared = {("body_pos", n) for n in a.info.scene_bodies} | {("site_pos", n) for n in a.info.scene_sites}
    assert moved == declared
    if declared:  # and loading one env's scene into the other makes those fields agree
        b.load_scene(a.scene())
        np.testing.assert_array_equal(ma.body_pos, mb.body_pos)
        np.testing.assert_array_equal(ma.site_pos, mb.site_pos)
    else:
        assert a.scene() == {}
    a.close()
    b.close()


@pytest.mark.parametrize("scene,why", [
    ({}, r"scene must hold \['body_pos'\] for button-press, not \[\]"),
    ({"body_pos": {"box": [0, 0.8]}}, "scene.body_pos.box must be 3 finite numbers"),
    ({"body_pos": {"box": [0, "x", 0]}}, "scene.body_pos.box must be 3 numbers"),
    ({"body_pos": {"box": [0, 0.8, float("nan")]}}, "scene.body_pos.box must be 3 finite numbers"),
    ({"body_pos": {"box": [0, 0.8, 0.1]}, "site_pos": {"goal": [0, 0, 0]}}, "scene must hold"),
])  # fmt: skip
def test_a_bad_scene_is_refused_and_leaves_the_model_alone(envs, scene, why):
    env = envs("button-press")
    before = env.scene()
    with pytest.raises(ValueError, match=why):
        env.load_scene(scene)
    assert env.scene() == before


def test_check_state_accepts_real_states_and_names_what_will_not_load(envs):
    env = envs("quadruped_walk")
    states = _rollout_states(env, 5)
    assert all(env.check_state(s) is None for s in states)
    assert env.check_state(states[0][:-1]) == "has 57 numbers, quadruped_walk's physics state has 58"
    bad = states[0].copy()
    bad[3] = np.inf
    assert env.check_state(bad) == "holds a non-finite number"
    bad[3] = -3e10  # qpos[2], the root's height
    assert env.check_state(bad) == "qpos[2] = -3e+10 is beyond MuJoCo's limit 1e+10"
