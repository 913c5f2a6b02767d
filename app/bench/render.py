"""``preflab bench render``: how fast segment pairs become clips here, against the renderer's own limit.

For each env, in one run and interleaved (other processes may share the CPU): raw ``Env.render`` frames/s
(mujoco.Renderer with the same size and scene flags, no encoding), the pipeline's frames/s (replay + render +
step counter + encode + atomic write), seconds per pair, bytes per clip, and pairs/s with 1 vs 2 worker
processes; then, with the app's own render workers and queue, the waits of an annotator labeling a pair
every 2 s (``app.bench.prefetch``). Results go to ``DIR/render.json``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import statistics
import time
from dataclasses import asdict
from pathlib import Path

import click
import numpy as np

from app.bench.prefetch import annotate_session
from app.render.pipeline import ClipRenderer, RenderConfig, select_gl_backend

BENCH_ENVS = ("walker_walk", "quadruped_walk", "button-press")
SEGMENT = 50  # steps per segment, the contract's segment_length


def make_segments(env_name: str, n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` physics-state segments (SEGMENT, state_dim) from one random-action episode."""
    from learner.envs import make_env

    env = make_env(env_name, seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    segments = []
    for _ in range(n):
        states = []
        for _ in range(SEGMENT):
            if env.step(rng.uniform(-1, 1, env.act_dim)).truncated:
                env.reset()
            states.append(env.physics_state())
        segments.append(np.array(states))
    env.close()
    return segments


def _scaling_child(env_name, pairs, media_dir, cfg, barrier, ends) -> None:
    """One worker process: warm its GL context, wait for the others, render its pairs, report the end."""
    with ClipRenderer(cfg) as r:
        r.frames(env_name, pairs[0][0][:1])
        barrier.wait()
        for left, right in pairs:
            r.render_pair(env_name, {"left_states": left, "right_states": right}, media_dir)
        ends.put(time.monotonic())


def measure_scaling(env_name: str, n_workers: int, pairs: list, media_dir: Path, cfg: RenderConfig) -> dict:
    """Pairs/s when ``n_workers`` processes render ``pairs`` (split evenly) at the same time."""
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker, as the supervisor starts them
    barrier, ends = ctx.Barrier(n_workers + 1), ctx.Queue()
    chunks = [pairs[i::n_workers] for i in range(n_workers)]
    procs = [
        ctx.Process(target=_scaling_child, args=(env_name, c, media_dir, cfg, barrier, ends)) for c in chunks
    ]
    for p in procs:
        p.start()
    barrier.wait(timeout=300)
    t0 = time.monotonic()
    wall = max(ends.get(timeout=600) for _ in procs) - t0
    for p in procs:
        p.join()
    return {
        "workers": n_workers,
        "pairs": len(pairs),
        "wall_s": round(wall, 3),
        "pairs_per_s": len(pairs) / wall,
    }


def _seconds(fn, *args) -> float:
    t = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t


def bench_env(
    env_name: str, out_dir: Path, cfg: RenderConfig, reps: int, workers: tuple[int, ...], annotate: int = 0
) -> dict:
    """All measurements for one env (see the module docstring)."""
    n_scaling = 2 * max(workers) * 2  # two pairs per worker at the widest setting
    n_annotate = annotate + max(workers) if annotate else 0  # plus one warm-up pair per worker
    segs = make_segments(env_name, 2 * (reps + n_scaling + n_annotate))
    pairs = [(segs[2 * i], segs[2 * i + 1]) for i in range(len(segs) // 2)]
    media = out_dir / "media" / env_name
    shutil.rmtree(media, ignore_errors=True)  # cached clips would make the pipeline look free
    raw_s, pipe_s, ratios = [], [], []
    with ClipRenderer(cfg) as r:
        env, opts = r.env(env_name), r.render_options(env_name)
        r.frames(env_name, segs[0][:2])  # make the GL context outside the timings
        for i, (left, right) in enumerate(pairs[:reps]):
            raw = (env.render, np.concatenate([left, right]), cfg.width, cfg.height, opts)
            pipe = (r.render_pair, env_name, {"left_states": left, "right_states": right}, media)
            # Alternate which goes first, so drifting load from other processes hits both alike.
            if i % 2 == 0:
                raw_s.append(_seconds(*raw))
                pipe_s.append(_seconds(*pipe))
            else:
                pipe_s.append(_seconds(*pipe))
                raw_s.append(_seconds(*raw))
            ratios.append(pipe_s[-1] / raw_s[-1])
    frames = 2 * SEGMENT
    clip_bytes = [p.stat().st_size for p in media.iterdir() if p.suffix == ".mp4"]
    scaling = [
        measure_scaling(env_name, n, pairs[reps : reps + n_scaling], media / f"workers{n}", cfg) for n in workers
    ]
    # The default RenderConfig: annotate_session's workers are the app's own render_worker processes.
    rest = segs[2 * (reps + n_scaling) :]
    sessions = (
        [annotate_session(env_name, rest[: 2 * (annotate + n)], out_dir / "annotate" / env_name, n) for n in workers]
        if annotate
        else []
    )
    return {
        "env": env_name,
        "size": [cfg.width, cfg.height],
        "scene": asdict(cfg.scene(env_name)),
        "raw_fps": frames / statistics.median(raw_s),
        "pipeline_fps": frames / statistics.median(pipe_s),
        "pipeline_over_raw": statistics.median(ratios),  # per frame, from adjacent measurements
        # Other processes move single ratios by +-0.05 here: the spread says how far to trust the median.
        "pipeline_over_raw_quartiles": [round(q, 3) for q in statistics.quantiles(ratios, n=4)[::2]],
        "seconds_per_pair": statistics.median(pipe_s),
        "seconds_per_pair_all": [round(s, 3) for s in pipe_s],
        "bytes_per_clip": int(statistics.mean(clip_bytes)),
        "scaling": scaling,
        "scaling_2_over_1": scaling[-1]["pairs_per_s"] / scaling[0]["pairs_per_s"]
        if len(scaling) > 1
        else None,
        "annotator_every_2s": sessions,
    }


def bench_render(
    env_names: tuple[str, ...] = BENCH_ENVS,
    out_dir: str | Path = "bench-render",
    config: RenderConfig | None = None,
    reps: int = 15,
    workers: tuple[int, ...] = (1, 2),
    annotate: int = 0,
) -> dict:
    """Measure rendering for each env, write ``out_dir/render.json`` and return what it holds."""
    backend = select_gl_backend()

    cfg = config or RenderConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": {"cpus": os.cpu_count(), "load_before": os.getloadavg(), "mujoco_gl": backend},
        "config": {k: v for k, v in asdict(cfg).items() if k != "scenes"},
        "envs": {name: bench_env(name, out, cfg, reps, workers, annotate) for name in env_names},
    }
    report["machine"]["load_after"] = os.getloadavg()
    tmp = out / "render.json.tmp"
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, out / "render.json")
    return report


@click.command("render")
@click.option(
    "--env", "env_names", multiple=True, default=BENCH_ENVS, show_default=True, help="Env (repeatable)."
)
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder for render.json."
)
@click.option("--reps", default=15, show_default=True, help="Interleaved raw/pipeline pairs per env.")
@click.option("--workers", default="1,2", show_default=True, help="Worker-process counts to compare.")
@click.option(
    "--annotate", default=15, show_default=True, help="Pairs a scripted annotator labels every 2 s (0: skip)."
)
def render_command(env_names: tuple[str, ...], out_dir: str, reps: int, workers: str, annotate: int) -> None:
    """Benchmark off-screen rendering and encoding; writes DIR/render.json."""
    counts = tuple(int(w) for w in workers.split(","))
    report = bench_render(env_names, out_dir, reps=reps, workers=counts, annotate=annotate)
    for name, r in report["envs"].items():
        click.echo(
            f"{name}: raw {r['raw_fps']:.0f} f/s, pipeline {r['pipeline_fps']:.0f} f/s "
            f"(x{r['pipeline_over_raw']:.2f}, quartiles {r['pipeline_over_raw_quartiles']}), "
            f"{r['seconds_per_pair']:.2f} s/pair, "
            f"{r['bytes_per_clip'] / 1000:.0f} kB/clip, 2 workers x{r['scaling_2_over_1'] or 0:.2f}"
        )
        for a in r["annotator_every_2s"]:
            click.echo(
                f"  annotator every {a['interval_s']:g} s, {a['workers']} worker(s): first pair after "
                f"{a['first_pair_wait_s']:.2f} s, then max wait {a['later_wait_max_s']:.2f} s over "
                f"{a['pairs'] - 1} pairs ({a['later_waits_over_0.1s']} over 0.1 s)"
            )
