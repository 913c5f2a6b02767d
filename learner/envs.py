"""One environment interface over DeepMind Control and Meta-World v3.

Every env steps with actions in [-1, 1], reports the true (task) reward and, for Meta-World, success,
and exposes its MuJoCo physics state so that stored segments can be replayed off-screen later.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

# dm_control and mujoco pick their GL backend when first imported; EGL works headless through Mesa.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (must follow the MUJOCO_GL default above)

# What a stored physics state holds: enough to redraw the scene (qpos, mocap) and to resume (qvel, act).
STATE_SPEC = int(
    mujoco.mjtState.mjSTATE_TIME
    | mujoco.mjtState.mjSTATE_QPOS
    | mujoco.mjtState.mjSTATE_QVEL
    | mujoco.mjtState.mjSTATE_ACT
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)  # = 1551; the layout is [time, qpos, qvel, act, mocap_pos, mocap_quat] (docs/pair-files.md)
#: MuJoCo's own bound on qpos / qvel / qacc (mjMAXVAL): beyond it mj_step resets the simulation.
MJ_MAXVAL = 1e10
#: A scene position further than this from the origin (metres) is not a Meta-World table-top scene.
SCENE_BOUND_M = 10.0


@dataclass(frozen=True)
class EnvInfo:
    """Static facts about a named env."""

    family: str  # "dmc" or "metaworld"
    task: tuple[str, str] | str  # (domain, task) for dm_control, the v3 env name for Meta-World
    episode_length: int  # steps; the paper's setups: DMC 1000, Meta-World 500
    camera: str  # camera used for clips shown to annotators, the same for every clip of the env
    # Meta-World's corner camera has its up axis pointing at the floor (xyaxes y = -0.2 -0.2 -1): the image
    # is rotated 180 degrees, not mirrored, so it is turned back by reversing both rows and columns.
    rotate_180: bool = False
    # What reset() moves in the *model* (not the state): Meta-World places its object and goal by writing
    # body / site positions, so redrawing a stored state needs them too (the "scene", docs/pair-files.md).
    scene_bodies: tuple[str, ...] = ()
    scene_sites: tuple[str, ...] = ()


ENVS: dict[str, EnvInfo] = {
    "walker_walk": EnvInfo("dmc", ("walker", "walk"), 1000, "side"),
    "quadruped_walk": EnvInfo("dmc", ("quadruped", "walk"), 1000, "y"),
    "cheetah_run": EnvInfo("dmc", ("cheetah", "run"), 1000, "side"),
    "cartpole_swingup": EnvInfo("dmc", ("cartpole", "swingup"), 1000, "fixed"),
    "button-press": EnvInfo("metaworld", "button-press-v3", 500, "corner", rotate_180=True, scene_bodies=("box",)),
    "window-open": EnvInfo("metaworld", "window-open-v3", 500, "corner", rotate_180=True,
                           scene_bodies=("window",), scene_sites=("goal",)),
    "drawer-open": EnvInfo("metaworld", "drawer-open-v3", 500, "corner", rotate_180=True,
                           scene_bodies=("drawer",), scene_sites=("goal",)),
    "door-open": EnvInfo("metaworld", "door-open-v3", 500, "corner", rotate_180=True,
                         scene_bodies=("door",), scene_sites=("goal",)),
}
ENV_NAMES = tuple(ENVS)


@dataclass(frozen=True)
class RenderOptions:
    """Scene flags for off-screen rendering; shadows and reflections cost 3-8x in software GL."""

    shadows: bool = False
    reflections: bool = False
    skybox: bool = True
    camera: str | None = None  # None: the env's own camera (EnvInfo.camera)
    msaa: int | None = None  # off-screen multisamples; None: the model's (4); 0 is ~2.5x faster on llvmpipe
    shadow_size: int | None = None  # shadow-map side in texels; None keeps the model's (2048-4096)


class Step(NamedTuple):
    """What one env step returns."""

    obs: np.ndarray  # (obs_dim,) float32
    reward: float  # the true task reward
    terminated: bool  # a true terminal state (never in these tasks, kept for the interface)
    truncated: bool  # the episode hit its time limit
    success: bool  # Meta-World's success flag; always False for dm_control


class Env:
    """Base class: the common reset/step/physics_state/render surface over one MuJoCo model."""

    def __init__(self, name: str, info: EnvInfo):
        self.name = name
        self.info = info
        self.episode_length = info.episode_length
        self._render_data: Any = None
        self._check_data: Any = None
        self._renderers: dict[tuple, mujoco.Renderer] = {}
        self._t = 0

    # Subclasses provide these three plus obs_dim/act_dim.
    def _model_data(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; ``seed`` reseeds the env's initial-state randomness."""
        raise NotImplementedError

    def step(self, action: np.ndarray) -> Step:
        """Apply ``action`` (clipped to [-1, 1]) for one control step."""
        raise NotImplementedError

    def physics_state(self) -> np.ndarray:
        """The MuJoCo state (time, qpos, qvel, act, mocap) of the current step, float64."""
        model, data = self._model_data()
        state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
        mujoco.mj_getState(model, data, state, STATE_SPEC)
        return state

    @property
    def state_dim(self) -> int:
        """Length of ``physics_state()``."""
        return int(mujoco.mj_stateSize(self._model_data()[0], STATE_SPEC))

    def scene(self) -> dict[str, dict[str, list[float]]]:
        """The model positions reset() chose (``{"body_pos": {name: [x, y, z]}, "site_pos": {...}}``);
        ``{}`` for envs whose model never changes (dm_control)."""
        model, _ = self._model_data()
        out = {}
        for key, names, get in (("body_pos", self.info.scene_bodies, model.body),
                                ("site_pos", self.info.scene_sites, model.site)):  # fmt: skip
            if names:
                out[key] = {n: [float(v) for v in get(n).pos] for n in names}
        return out

    def load_scene(self, scene: dict | None) -> None:
        """Write a stored ``scene()`` into this env's model (so use an env kept for rendering or checks).

        Raises ``ValueError`` naming what is wrong: names other than the env's, not 3 finite numbers,
        further than ``SCENE_BOUND_M`` from the origin.
        """
        scene = {} if scene is None else scene
        if not isinstance(scene, dict):
            raise ValueError("scene must be an object")
        want = {"body_pos": self.info.scene_bodies, "site_pos": self.info.scene_sites}
        want = {k: v for k, v in want.items() if v}
        if set(scene) != set(want):
            raise ValueError(f"scene must hold {sorted(want) or 'nothing'} for {self.name}, not {sorted(scene)}")
        model, _ = self._model_data()
        staged = []
        for key, names in want.items():
            group = scene[key]
            if not isinstance(group, dict) or set(group) != set(names):
                raise ValueError(f"scene.{key} must name exactly {list(names)}")
            for n in names:
                try:
                    pos = np.asarray(group[n], dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"scene.{key}.{n} must be 3 numbers") from None
                if pos.shape != (3,) or not np.isfinite(pos).all():
                    raise ValueError(f"scene.{key}.{n} must be 3 finite numbers")
                if np.abs(pos).max() > SCENE_BOUND_M:
                    raise ValueError(f"scene.{key}.{n} lies beyond {SCENE_BOUND_M:g} m of the origin")
                staged.append(((model.body if key == "body_pos" else model.site)(n), pos))
        for item, pos in staged:  # all checked first: a bad scene leaves the model as it was
            item.pos = pos

    def check_state(self, state: np.ndarray) -> str | None:
        """Why ``state`` (a ``physics_state()`` vector) does not load into this env's simulator, or None.

        It is set on a private MjData and run through ``mj_forward``: wrong length, a qpos / qvel / qacc
        beyond MuJoCo's ``mjMAXVAL`` (what makes ``mj_step`` reset, and dm_control raise PhysicsError)
        or non-finite kinematics are refused. (Quaternions are not: MuJoCo normalises them, and Meta-World
        itself writes the mocap quaternion (1, 0, 1, 0).)
        """
        model, _ = self._model_data()
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_dim,):
            return f"has {state.size} numbers, {self.name}'s physics state has {self.state_dim}"
        if not np.isfinite(state).all():
            return "holds a non-finite number"
        if self._check_data is None:
            self._check_data = mujoco.MjData(model)
        data = self._check_data
        mujoco.mj_setState(model, data, state, STATE_SPEC)
        for field, values in (("qpos", data.qpos), ("qvel", data.qvel)):
            big = np.flatnonzero(np.abs(values) > MJ_MAXVAL)
            if big.size:
                return f"{field}[{big[0]}] = {values[big[0]]:g} is beyond MuJoCo's limit {MJ_MAXVAL:g}"
        mujoco.mj_forward(model, data)
        if not (np.isfinite(data.qacc).all() and np.isfinite(data.xpos).all()):
            return "the simulator computes non-finite accelerations or positions from it"
        big = np.flatnonzero(np.abs(data.qacc) > MJ_MAXVAL)
        if big.size:
            return f"the simulator computes qacc[{big[0]}] = {data.qacc[big[0]]:g}, beyond MuJoCo's limit"
        return None

    def render(
        self, states: np.ndarray, width: int = 256, height: int = 256, options: RenderOptions | None = None,
        scene: dict | None = None,
    ) -> np.ndarray:
        """Replay stored physics states off-screen; returns (T, height, width, 3) uint8, top row first.

        The live simulation is untouched: states are set on a private MjData, and one renderer per
        frame size is created once and reused. ``scene`` (a stored ``scene()``) is loaded into the
        model first (``load_scene``); without it the model's current scene is drawn.
        """
        opts = options or RenderOptions()
        if scene is not None:
            self.load_scene(scene)
        model, _ = self._model_data()
        if self._render_data is None:
            self._render_data = mujoco.MjData(model)
        data = self._render_data
        key = (width, height, opts.msaa, opts.shadow_size)
        renderer = self._renderers.get(key)
        if renderer is None:
            # The GL context reads these when it is made; the model's own values are put back after.
            quality = model.vis.quality
            saved = quality.offsamples, quality.shadowsize
            if opts.msaa is not None:
                quality.offsamples = opts.msaa
            if opts.shadow_size is not None:
                quality.shadowsize = opts.shadow_size
            try:
                renderer = mujoco.Renderer(model, height=height, width=width)
            finally:
                quality.offsamples, quality.shadowsize = saved
            self._renderers[key] = renderer
        camera = opts.camera or self.info.camera
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        frames = np.empty((len(states), height, width, 3), dtype=np.uint8)
        for i, state in enumerate(states):
            mujoco.mj_setState(model, data, state, STATE_SPEC)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            flags = renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = opts.shadows
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = opts.reflections
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = opts.skybox
            renderer.render(out=frames[i])
        return np.ascontiguousarray(frames[:, ::-1, ::-1]) if self.info.rotate_180 else frames

    def close(self) -> None:
        """Free the off-screen renderers."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


class DMCEnv(Env):
    """A dm_control suite task; observations are the task's dict flattened in its own order."""

    def __init__(self, name: str, info: EnvInfo, seed: int):
        super().__init__(name, info)
        from dm_control import suite  # imported here so MUJOCO_GL is settled first

        domain, task = info.task
        self._env = suite.load(domain, task, task_kwargs={"random": seed}, visualize_reward=False)
        spec = self._env.action_spec()
        self._act_low, self._act_high = spec.minimum, spec.maximum
        self.act_dim = int(np.prod(spec.shape))
        self.obs_dim = int(sum(np.prod(v.shape) for v in self._env.observation_spec().values()))

    def _model_data(self):
        return self._env.physics.model.ptr, self._env.physics.data.ptr

    @staticmethod
    def _flat(observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in observation.values()])

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # dm_control draws initial states from task.random; reseeding it makes reset(seed) repeatable.
            self._env.task.random.seed(seed)
        self._t = 0
        return self._flat(self._env.reset().observation)

    def step(self, action: np.ndarray) -> Step:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        # Map [-1, 1] onto the actuators' range (it is [-1, 1] already for these tasks).
        a = self._act_low + (a + 1.0) * 0.5 * (self._act_high - self._act_low)
        ts = self._env.step(a)
        self._t += 1
        truncated = ts.last() or self._t >= self.episode_length
        return Step(self._flat(ts.observation), float(ts.reward or 0.0), False, truncated, False)


class MetaWorldEnv(Env):
    """A Meta-World v3 task, goal observable, with the goal fixed by the seed (as in PEBBLE/SURF)."""

    def __init__(self, name: str, info: EnvInfo, seed: int):
        super().__init__(name, info)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{info.task}-goal-observable"]
        self._env = cls(seed=seed)
        self.obs_dim = int(self._env.observation_space.shape[0])
        self.act_dim = int(self._env.action_space.shape[0])

    def _model_data(self):
        return self._env.model, self._env.data

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._t = 0
        obs, _ = self._env.reset(seed=seed)
        return np.asarray(obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> Step:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self._env.step(a)
        self._t += 1
        truncated = bool(truncated) or self._t >= self.episode_length
        return Step(
            np.asarray(obs, dtype=np.float32), float(reward), bool(terminated), truncated,
            bool(info.get("success", 0.0) > 0.5),
        )


def make_env(name: str, seed: int = 0) -> Env:
    """Build the named env (see ``ENV_NAMES``) with its randomness seeded by ``seed``."""
    info = ENVS.get(name)
    if info is None:
        raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENV_NAMES)}")
    cls = DMCEnv if info.family == "dmc" else MetaWorldEnv
    return cls(name, info, seed)
