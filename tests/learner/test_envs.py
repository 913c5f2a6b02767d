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
