"""app/render.py: clips decode to the segment's frames, are content-addressed and atomic, play in Chromium,
and Meta-World comes out the right way up."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.render.pipeline import ClipRenderer, RenderConfig, clip_key, stamp_step

H = 50  # segment length of the contract
COUNTER_ROWS = 24  # the burned-in step counter lives above this row


def segment(env_name: str, seed: int, length: int = H) -> np.ndarray:
    """Physics states of ``length`` random-action steps: (T, state_dim)."""
    from learner.envs import make_env

    env = make_env(env_name, seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(length):
        env.step(rng.uniform(-1, 1, env.act_dim))
        states.append(env.physics_state())
    return np.array(states)


@pytest.fixture(scope="module")
def renderer():
    # Closed explicitly: a GL context left to __del__ at interpreter exit raises EGLError there.
    with ClipRenderer() as r:
        yield r


def decode(path: Path) -> np.ndarray:
    """Every frame of a clip as RGB: (T, H, W, 3) uint8, through OpenCV's own FFmpeg."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1][..., ::-1])
    cap.release()
    return np.stack(frames)


def test_stamp_step_draws_only_top_left():
    a = np.full((240, 320, 3), 90, np.uint8)
    b = a.copy()
    stamp_step(a, 7, 50)
    stamp_step(b, 37, 50)
    changed = np.argwhere((a != 90).any(axis=2))
    assert changed[:, 0].max() < COUNTER_ROWS and changed[:, 1].max() < 80
    assert (a != b).any()  # "7/50" and "37/50" are told apart


def test_clip_key_depends_on_states_and_settings():
    s = np.arange(12.0).reshape(3, 4)
    key = clip_key("walker_walk", s, RenderConfig())
    assert key == clip_key("walker_walk", s.copy(), RenderConfig())
    assert key != clip_key("walker_walk", s + 1e-9, RenderConfig())
    assert key != clip_key("walker_walk", s, RenderConfig(width=256, height=256))
    assert key != clip_key("cheetah_run", s, RenderConfig())


@pytest.mark.slow
def test_pair_clips_decode_to_moving_frames(renderer, tmp_path):
    left, right = segment("walker_walk", 1), segment("walker_walk", 2)
    fields = renderer.render_pair("walker_walk", {"left_states": left, "right_states": right}, tmp_path)
    assert fields["left_clip_webm"] is None and fields["left_clip"] != fields["right_clip"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([fields["left_clip"], fields["right_clip"]])
    clip = decode(tmp_path / fields["left_clip"])
    assert clip.shape == (H, 240, 320, 3)
    assert clip.std() > 20  # not a blank frame
    body = clip[:, COUNTER_ROWS:].astype(np.int16)
    motion = np.abs(np.diff(body, axis=0)).mean(axis=(1, 2, 3))
    assert (motion > 0.2).all(), motion  # the walker moves between every two steps
    # The decoded video is the rendered segment (H.264 at crf 23 keeps PSNR well above 28 dB).
    rendered = renderer.frames("walker_walk", left).astype(np.float64)
    mse = ((clip.astype(np.float64) - rendered) ** 2).mean()
    assert 10 * np.log10(255**2 / mse) > 28
    # Same states again: served from the media folder, nothing re-encoded.
    mtime = (tmp_path / fields["left_clip"]).stat().st_mtime_ns
    again = renderer.render_pair("walker_walk", {"left_states": left, "right_states": right}, tmp_path)
    assert again == fields and (tmp_path / fields["left_clip"]).stat().st_mtime_ns == mtime


@pytest.mark.slow
def test_failed_encode_leaves_no_file(tmp_path):
    bad = ClipRenderer(RenderConfig(x264_preset="no-such-preset"))  # ffmpeg starts, then libx264 refuses
    try:
        with pytest.raises(RuntimeError, match="ffmpeg failed"):
            bad.render_clips("walker_walk", [segment("walker_walk", 3, 5)], tmp_path)
    finally:
        bad.close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_error_mid_render_kills_both_encoders_and_leaves_no_file(renderer, tmp_path):
    good = segment("walker_walk", 3, 5)
    bad = good[:, :-1]  # one state value short: MuJoCo refuses it on the first frame
    with pytest.raises(Exception, match="size|shape|length|dimension"):
        renderer.render_clips("walker_walk", [good, bad], tmp_path)
    assert list(tmp_path.iterdir()) == []  # no clip, no temp file


@pytest.mark.parametrize(
    "kwargs", [{"width": 321}, {"height": 8}, {"formats": ("avi",)}, {"formats": ()}, {"bframes": -1}]
)
def test_render_config_refuses_what_cannot_encode(kwargs):
    with pytest.raises(ValueError, match="clip|bframes"):
        RenderConfig(**kwargs)


@pytest.mark.slow
def test_metaworld_frames_upright_not_mirrored(renderer):
    frame = renderer.frames("button-press", segment("button-press", 0, 2))[-1].astype(np.int16)
    r, g, b = frame[..., 0], frame[..., 1], frame[..., 2]
    h, w = r.shape
    # Upright: the flat grey wall fills the top half, the brown wooden table top the bottom half.
    wood = (r - b > 30) & (r - g > 15) & (r - g < 70) & (r < 200)
    wall = (np.abs(r - g) < 6) & (np.abs(g - b) < 6) & (r > 100) & (r < 140)
    assert wood[h // 2 :].mean() > 0.2 and wood[h // 2 :].mean() > 3 * wood[: h // 2].mean()
    assert wall[: h // 2].mean() > 0.5 and wall[: h // 2].mean() > 3 * wall[h // 2 :].mean()
    # Not mirrored: the corner camera sees the arm's base to the right of the yellow button box.
    red_cols = np.argwhere((r > 100) & (g < 50) & (b < 50))[:, 1]
    yellow_cols = np.argwhere((r > 150) & (g > 110) & (b < 60))[:, 1]
    assert len(red_cols) > 500 and len(yellow_cols) > 100
    assert np.median(red_cols) > np.median(yellow_cols) + w // 8


def box_x(frame: np.ndarray) -> float:
    """Mean column of the yellow button box in a button-press frame (where the object sits)."""
    f = frame.astype(np.int16)
    cols = np.argwhere((f[..., 0] > 150) & (f[..., 1] > 110) & (f[..., 2] < 60))[:, 1]
    assert len(cols) > 100, "no button box in the frame"
    return float(cols.mean())


@pytest.mark.slow
def test_metaworld_segment_is_drawn_in_its_own_scene(renderer):
    from learner.envs import make_env

    states = segment("button-press", 5, 2)  # seed 5 puts the button box 7.5 cm from seed 0's
    env = make_env("button-press", 5)  # the simulator that took these states
    try:
        truth = env.render(states, 320, 240, renderer.render_options("button-press"))[:, COUNTER_ROWS:]
        scene = env.scene()
    finally:
        env.close()
    drawn = renderer.frames("button-press", states, scene)[:, COUNTER_ROWS:]
    assert np.array_equal(drawn, truth)  # exactly the picture the states were taken in
    seed0 = renderer.frames("button-press", states)[:, COUNTER_ROWS:]  # no scene: seed 0's model, as before
    assert abs(box_x(seed0[-1]) - box_x(truth[-1])) > 5  # so seed 0's model draws the box elsewhere
    again = renderer.frames("button-press", states, scene)[:, COUNTER_ROWS:]
    assert np.array_equal(again, truth)  # a scene loaded for one segment does not linger into the next
    assert clip_key("button-press", states, RenderConfig(), scene) != clip_key("button-press", states, RenderConfig())
    assert clip_key("walker_walk", states, RenderConfig(), {}) == clip_key("walker_walk", states, RenderConfig())


def _probe(code: str, **env) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    return subprocess.run(
        [sys.executable, "-c", code],
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).parents[3],
    )


@pytest.mark.slow
def test_gl_backend_probe_picks_egl_or_names_packages():
    ok = _probe("import app.render.pipeline as r, os; print(r.select_gl_backend(), os.environ['MUJOCO_GL'])")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.split() == ["egl", "egl"]
    bad = _probe("import app.render.pipeline as r; r.select_gl_backend(('nonesuch',))")
    assert bad.returncode != 0 and "libegl1" in bad.stderr and "libosmesa6" in bad.stderr
    kept = _probe("import app.render.pipeline as r; print(r.select_gl_backend())", MUJOCO_GL="osmesa")
    assert kept.stdout.strip() == "osmesa"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_chromium_plays_the_mp4(renderer, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api")
    (name,) = renderer.render_clips("walker_walk", [segment("walker_walk", 4)], tmp_path)
    (tmp_path / "index.html").write_text("<!doctype html><title>clip</title>")
    js = """src => new Promise(done => {
      const v = document.createElement('video'); v.muted = true;
      v.onloadeddata = () => { v.currentTime = 1.0;
        v.onseeked = () => done([v.videoWidth, v.videoHeight, v.duration]); };
      v.onerror = () => done(['error', v.error && v.error.code]); v.src = src; })"""
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto((tmp_path / "index.html").as_uri())
            width, height, duration = page.evaluate(js, (tmp_path / name["mp4"]).as_uri())
        finally:
            browser.close()
    assert (width, height) == (320, 240)
    assert duration == pytest.approx(H / 30, abs=0.05)


def test_sweep_temps_removes_only_old_temp_files(tmp_path):
    from app.render.pipeline import sweep_temps

    old_tmp, new_tmp, clip = tmp_path / ".x.mp4.ab12.tmp", tmp_path / ".y.mp4.cd34.tmp", tmp_path / "x.mp4"
    for p in (old_tmp, new_tmp, clip):
        p.write_bytes(b"data")
    os.utime(old_tmp, (1, 1))
    os.utime(clip, (1, 1))
    assert sweep_temps(tmp_path, older_than_s=600) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([new_tmp.name, clip.name])


@pytest.mark.slow
def test_bench_render_reports_rates_sizes_and_scaling(tmp_path):
    from app.bench.render import bench_render

    report = bench_render(("cartpole_swingup",), tmp_path, reps=3, workers=(1,))
    r = report["envs"]["cartpole_swingup"]
    assert json.loads((tmp_path / "render.json").read_text()) == json.loads(json.dumps(report))
    assert r["raw_fps"] > 5 and r["pipeline_fps"] > 5
    # The pipeline does the raw render and more: far below 1x would mean it skipped frames.
    assert 0.8 < r["pipeline_over_raw"] < 5 and len(r["pipeline_over_raw_quartiles"]) == 2
    assert len(r["seconds_per_pair_all"]) == 3 and 2_000 < r["bytes_per_clip"] < 500_000
    assert r["scaling"][0]["workers"] == 1 and r["scaling"][0]["pairs"] == 4
