"""Segment pairs -> browser clips: replay physics states off-screen (learner.envs), burn in a step counter,
pipe the frames to ffmpeg (H.264 MP4, optionally VP9 WebM) and write them atomically under
content-addressed names in the media folder.

Call ``select_gl_backend()`` before anything imports mujoco: MuJoCo fixes its GL platform at import time.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import subprocess
import threading
import time
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from app.render.gl import GL_BACKENDS, GL_PACKAGES, select_gl_backend  # noqa: F401 - callers import them from here

CLIP_VERSION = 2  # bump when the look of a clip changes, so content-addressed names change too


@dataclass(frozen=True)
class SceneFlags:
    """How one env's clips are lit; software GL pays 2-4x for each of shadows, reflections and MSAA."""

    shadows: bool = False
    """Shadow mapping: anchors bodies to the floor where the camera looks down (contacts, height)."""
    reflections: bool = False
    """Mirror floors: a reflected limb reads as a second limb, so off everywhere."""
    skybox: bool = True
    """Background texture; cheap, and a black void hides the horizon."""
    msaa: int = 0
    """Off-screen multisamples (model default 4): 4x costs ~2.5x on llvmpipe for slightly softer edges."""
    shadow_size: int = 1024
    """Shadow-map side in texels (models ask 2048-4096); 1024 is sharp enough at 320x240 and ~2x cheaper."""
    camera: str | None = None
    """Camera name; None uses the env's own (learner.envs.ENVS)."""


def default_scenes() -> dict[str, SceneFlags]:
    """Per-env flags chosen by looking at frames of each setting (see docs/benchmarks.md)."""
    side_view = SceneFlags()  # camera at body height: feet meet the floor line visibly without shadows
    return {
        "walker_walk": side_view,
        "cheetah_run": side_view,
        "cartpole_swingup": SceneFlags(),
        # The "y" camera looks down on the quadruped: without shadows its feet seem to float.
        "quadruped_walk": SceneFlags(shadows=True, shadow_size=512),
        # Shadows would help judge gripper height but cost ~3x (17 vs 50 frames/s); the table edge and
        # perspective carry depth well enough, so Meta-World renders unshadowed.
        "button-press": SceneFlags(),
        "window-open": SceneFlags(),
        "drawer-open": SceneFlags(),
        "door-open": SceneFlags(),
    }


@dataclass(frozen=True)
class RenderConfig:
    """What a clip looks like and how it is encoded."""

    width: int = 320
    """Frame width in pixels (a multiple of 16 keeps H.264 macroblocks whole)."""
    height: int = 240
    """Frame height in pixels."""
    fps: int = 30
    """Playback rate; 50 steps last 1.7 s (DMC runs at 40 Hz, Meta-World at 80 Hz: slowed a little)."""
    formats: tuple[str, ...] = ("mp4",)
    """Containers to write: "mp4" (H.264, plays in Chromium and Safari) and/or "webm" (VP9)."""
    crf: int = 23
    """x264 constant-rate factor (its default); VP9 gets ``crf + 10``, its scale being coarser."""
    x264_preset: str = "veryfast"
    """x264 speed preset; "ultrafast" encodes faster for larger files (see docs/benchmarks.md)."""
    bframes: int = 0
    """x264 B-frames (veryfast asks 3): here they cost ~25 % more encode time for ~7 % smaller clips."""
    x264_params: str = "me=dia:subme=1:rc-lookahead=5"
    """Extra x264 options over the preset: cheaper motion search and a short lookahead (less tail after
    the last frame) take walker's pipeline from ~1.17x to ~1.11x its raw renderer, for ~13 % larger clips."""
    step_counter: bool = True
    """Burn "step/total" into the top-left corner so annotators can name a moment."""
    encoder_threads: int = 1
    """Threads per ffmpeg; one, so that rendering and encoding each keep a core when two run at once."""
    encoder_nice: int = 10
    """Niceness added to ffmpeg: the renderer keeps the cores and x264 fills its single-threaded gaps."""
    scenes: Mapping[str, SceneFlags] = field(default_factory=default_scenes)
    """Scene flags per env name; unknown envs get ``SceneFlags()``."""

    def __post_init__(self):
        # YUV 4:2:0 halves both sides: odd sizes have no chroma layout.
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            raise ValueError(f"clip size must be even and at least 16x16, not {self.width}x{self.height}")
        unknown = set(self.formats) - {"mp4", "webm"}
        if unknown or not self.formats:
            raise ValueError(f"clip formats must be among mp4, webm, not {list(self.formats)}")
        if any(c.isspace() for c in self.x264_params):
            raise ValueError(f"x264_params is key=value:key=value without spaces, not {self.x264_params!r}")
        if self.bframes < 0:
            raise ValueError(f"bframes must be >= 0, not {self.bframes}")
        if not 0 <= self.encoder_nice <= 19:
            raise ValueError(f"encoder_nice must be in 0..19, not {self.encoder_nice}")

    def scene(self, env_name: str) -> SceneFlags:
        """The flags for ``env_name``."""
        return self.scenes.get(env_name, SceneFlags())


def _ffmpeg_args(fmt: str, cfg: RenderConfig) -> list[str]:
    threads = f"-threads {cfg.encoder_threads}"
    if fmt == "mp4":
        # faststart puts the index first, so the browser starts playing before the whole file is in.
        x264 = f"-c:v libx264 -preset {cfg.x264_preset} -bf {cfg.bframes} -crf {cfg.crf} -pix_fmt yuv420p {threads}"
        if cfg.x264_params:
            x264 += f" -x264-params {cfg.x264_params}"
        return f"{x264} -movflags +faststart -f mp4".split()
    if fmt == "webm":
        return (
            f"-c:v libvpx-vp9 -deadline realtime -cpu-used 8 -b:v 0 -crf {cfg.crf + 10} -pix_fmt yuv420p "
            f"{threads} -f webm"
        ).split()
    raise ValueError(f"unknown clip format {fmt!r}; use mp4 or webm")


class _Encoder:
    """One ffmpeg process fed raw frames from a thread, so rendering never waits on the pipe.

    The thread starts ffmpeg itself (exec takes ~10 ms here, overlapped with the first frames rendering)
    and converts RGB to YUV 4:2:0 with OpenCV (0.1 ms a frame): ffmpeg's own conversion costs ~0.4 ms
    a frame here, and half the bytes cross the pipe.
    """

    def __init__(self, paths: Mapping[str, Path], cfg: RenderConfig):
        import imageio_ffmpeg

        self.paths = dict(paths)
        self.temps = {f: p.with_name(f".{p.name}.{uuid.uuid4().hex[:8]}.tmp") for f, p in self.paths.items()}
        size, fps = f"{cfg.width}x{cfg.height}", cfg.fps
        self.cmd = [
            imageio_ffmpeg.get_ffmpeg_exe(),
            *f"-hide_banner -loglevel error -y -f rawvideo -pix_fmt yuv420p -s {size} -r {fps} -i -".split(),
        ]
        for fmt, tmp in self.temps.items():
            self.cmd += [*_ffmpeg_args(fmt, cfg), str(tmp)]
        self.nice = cfg.encoder_nice
        self.proc: subprocess.Popen | None = None
        self.spawn_error: OSError | None = None
        self.cancelled = False
        self.frames: queue.Queue[np.ndarray | None] = queue.Queue()
        self.pump = threading.Thread(target=self._pump, daemon=True)
        self.pump.start()

    def _pump(self) -> None:
        try:
            self.proc = subprocess.Popen(self.cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as exc:
            self.spawn_error = exc
            return
        if self.nice:
            # Before the first frame is written, so x264's threads (made on the first frame) inherit it.
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, self.nice)
        assert self.proc.stdin is not None
        try:
            while (frame := self.frames.get()) is not None and not self.cancelled:
                self.proc.stdin.write(memoryview(cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420)))
        except BrokenPipeError:
            pass  # ffmpeg died; finish() reports its stderr
        finally:
            self.proc.stdin.close()

    def write(self, frame: np.ndarray) -> None:
        self.frames.put(frame)

    def end(self) -> None:
        self.frames.put(None)

    def finish(self) -> dict[str, str]:
        """Wait for ffmpeg, then move each finished file into place (fsync first: names are trusted)."""
        self.pump.join()
        if self.spawn_error is not None:
            raise RuntimeError(f"cannot start ffmpeg ({self.cmd[0]}): {self.spawn_error}")
        assert self.proc is not None and self.proc.stderr is not None
        with self.proc.stderr:
            err = self.proc.stderr.read().decode(errors="replace")
        if self.proc.wait() != 0:
            self.discard()
            raise RuntimeError(f"ffmpeg failed ({self.proc.returncode}): {err.strip()[-500:]}")
        for fmt, tmp in self.temps.items():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, self.paths[fmt])
        return {fmt: p.name for fmt, p in self.paths.items()}

    def discard(self) -> None:
        """Stop feeding, kill ffmpeg and delete its temp files (after ``end()``)."""
        self.cancelled = True
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # first: a feeding thread blocked on a stuck ffmpeg's pipe gets EPIPE and ends
        self.pump.join()
        if self.proc is not None:  # (the thread may have started it after the check above)
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            if self.proc.stderr is not None:
                self.proc.stderr.close()
        for tmp in self.temps.values():
            tmp.unlink(missing_ok=True)


def sweep_temps(media_dir: Path, older_than_s: float = 600.0) -> int:
    """Delete temp files a killed worker left in ``media_dir`` (old enough that no live ffmpeg owns them)."""
    cutoff, n = time.time() - older_than_s, 0
    for tmp in Path(media_dir).glob(".*.tmp"):
        if tmp.stat().st_mtime < cutoff:
            tmp.unlink(missing_ok=True)
            n += 1
    return n


def clip_key(env_name: str, states: np.ndarray, cfg: RenderConfig, scene: Mapping | None = None) -> str:
    """Content address of a clip: hash of the states, the scene they are drawn in and every setting that
    changes its pixels (an empty or absent scene keeps the names clips had before scenes were stored)."""
    states = np.ascontiguousarray(states, dtype=np.float64)
    settings: dict = {
        "v": CLIP_VERSION,
        "env": env_name,
        "scene": asdict(cfg.scene(env_name)),
        "size": [cfg.width, cfg.height],
        "fps": cfg.fps,
        "crf": cfg.crf,
        "counter": cfg.step_counter,
        "shape": list(states.shape),
    }
    if scene:  # the same states draw another picture where Meta-World's object sits elsewhere
        settings["model_scene"] = scene
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    h.update(states.tobytes())
    return f"{env_name}-{h.hexdigest()[:24]}"


def stamp_step(frame: np.ndarray, step: int, total: int) -> None:
    """Draw "step/total" in a dark box at the top-left of ``frame`` (H, W, 3) in place."""
    text = f"{step}/{total}"
    scale = max(frame.shape[0] / 480, 0.35)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(frame, (0, 0), (w + 6, h + base + 6), (0, 0, 0), -1)
    cv2.putText(frame, text, (3, h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


class ClipRenderer:
    """Renders clips for any env, keeping one env (so one GL context per frame size) alive per name."""

    def __init__(self, config: RenderConfig | None = None):
        self.config = config or RenderConfig()
        self._envs: dict = {}
        self._seed_scenes: dict[tuple[str, int], dict] = {}

    def env(self, env_name: str):
        """The env that renders ``env_name``'s clips (made once; each segment loads its own scene into it)."""
        if env_name not in self._envs:
            from learner.envs import make_env  # after select_gl_backend(): importing it loads mujoco

            env = self._envs[env_name] = make_env(env_name, seed=0)
            self._seed_scenes[(env_name, 0)] = env.scene()  # before any segment's scene is loaded into it
        return self._envs[env_name]

    def scene_of_seed(self, env_name: str, seed: int) -> dict:
        """The scene an env made with ``seed`` draws (``Env.scene()``: Meta-World's object and goal; {} for
        dm_control), computed once per (env, seed)."""
        key = (env_name, int(seed))
        if key not in self._seed_scenes:
            from learner.envs import ENVS, make_env

            if not (ENVS[env_name].scene_bodies or ENVS[env_name].scene_sites):
                return {}  # dm_control: one model whatever the seed
            env = make_env(env_name, seed=int(seed))
            try:
                self._seed_scenes[key] = env.scene()
            finally:
                env.close()
        return self._seed_scenes[key]

    def render_options(self, env_name: str):
        """``learner.envs.RenderOptions`` for ``env_name``'s scene flags."""
        from learner.envs import RenderOptions

        s = self.config.scene(env_name)
        return RenderOptions(
            shadows=s.shadows, reflections=s.reflections, skybox=s.skybox, camera=s.camera,
            msaa=s.msaa, shadow_size=s.shadow_size,
        )

    def iter_frames(self, env_name: str, states: np.ndarray, scene: Mapping | None = None):
        """Yield stamped (H, W, 3) uint8 frames one by one, so encoding overlaps rendering. ``scene``: the
        model positions the states were taken in (``Env.scene()``); None: those of seed 0."""
        env, opts, cfg = self.env(env_name), self.render_options(env_name), self.config
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        # Loaded for every segment: the env is shared, and the previous segment's scene must not linger.
        env.load_scene(dict(scene) if scene is not None else self.scene_of_seed(env_name, 0))
        for i in range(len(states)):
            frame = env.render(states[i : i + 1], cfg.width, cfg.height, opts)[0]
            if cfg.step_counter:
                stamp_step(frame, i + 1, len(states))
            yield frame

    def frames(self, env_name: str, states: np.ndarray, scene: Mapping | None = None) -> np.ndarray:
        """All frames of one segment: (T, H, W, 3) uint8, top row first."""
        return np.stack(list(self.iter_frames(env_name, states, scene)))

    def render_clips(
        self, env_name: str, segments: list[np.ndarray], media_dir: Path, scenes: list[Mapping | None] | None = None
    ) -> list[dict[str, str]]:
        """Encode each segment's states (drawn in its scene, ``iter_frames``) as clips in ``media_dir``;
        returns {format: file name} per segment.

        All ffmpeg processes start at once and are fed while the next segment renders; clips that exist
        already (same content address) are not rendered again.
        """
        media_dir = Path(media_dir)
        media_dir.mkdir(parents=True, exist_ok=True)
        scenes = list(scenes) if scenes is not None else [None] * len(segments)
        jobs = []
        for states, scene in zip(segments, scenes, strict=True):
            key = clip_key(env_name, states, self.config, scene)
            paths = {fmt: media_dir / f"{key}.{fmt}" for fmt in self.config.formats}
            jobs.append(
                (
                    states,
                    scene,
                    paths,
                    None if all(p.exists() for p in paths.values()) else _Encoder(paths, self.config),
                )
            )
        try:
            for states, scene, _, enc in jobs:
                if enc is not None:
                    for frame in self.iter_frames(env_name, states, scene):
                        enc.write(frame)
                    enc.end()
            return [enc.finish() if enc else {f: p.name for f, p in paths.items()} for _, _, paths, enc in jobs]
        except BaseException:
            for _, _, _, enc in jobs:
                if enc is not None:
                    enc.end()
                    enc.discard()
            raise

    def render_pair(
        self, env_name: str, arrays: Mapping[str, np.ndarray], media_dir: Path, scene: Mapping | None = None
    ) -> dict[str, str | None]:
        """Clips of a pair payload (app.store.payload keys), each side drawn in ``scene[side]`` (``Pair.scene``;
        None: seed 0's); returns Pair's clip fields, e.g. ``left_clip``."""
        scene = scene or {}
        segments = [arrays["left_states"], arrays["right_states"]]
        left, right = self.render_clips(env_name, segments, media_dir, [scene.get("left"), scene.get("right")])
        return {
            "left_clip": left.get("mp4"),
            "right_clip": right.get("mp4"),
            "left_clip_webm": left.get("webm"),
            "right_clip_webm": right.get("webm"),
        }

    def close(self) -> None:
        """Free every GL context now, while the GL library is still loaded (not in ``__del__`` at exit)."""
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def __enter__(self) -> ClipRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
