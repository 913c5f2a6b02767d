"""``preflab bench pseudo-render``: what watching pseudo-labels costs the render worker (issue 26).

After each self-training fit the app stores a sample of the pseudo-labels the teacher kept (20 pairs,
``app.store.pseudo``) and the render workers make their clips like any pair's, after every pair a person waits
for. This bench runs a real ``Learner`` under the app's oracle setup (``OracleSQLTeacher`` and ``SQLSink`` on a
temp SQLite file, random actions only, as ``preflab bench strips``) through one feedback session and its fit,
then times:

- **the worker**: one real render worker (``app.render.worker.run_worker``, started cold: GL context, env,
  scene) rendering the fit's sample, claim to finished pair, wall and CPU seconds (this process and its ffmpeg
  children);
- **per pair, warm**: the same pairs again and the session's query pairs (what people are shown) through one
  warm ``ClipRenderer``, so a pseudo-label pair's cost reads against a labeling pair's; clip bytes on disk.

Results go to ``DIR/pseudo_render.json``.
"""

from __future__ import annotations

import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import click
from sqlalchemy import select
from sqlmodel import Session

from app.runtime.human_teacher import OracleSQLTeacher
from app.store.engine import make_engine
from app.store.migrations import migrate
from app.store.models import Pair, PseudoSample, Run
from app.store.payload import decode_payload
from app.store.sql_sink import SQLSink


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the encoders) so far."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _render_warm(renderer, env: str, pairs: list[Pair], scene: dict, out: Path) -> dict:
    """Each pair's clips through ``renderer`` (warmed up on the first pair, not counted); seconds per pair."""
    renderer.render_pair(env, decode_payload(pairs[0].payload), out, scene)
    times, cpu = [], []
    for p in pairs:
        arrays = decode_payload(p.payload)
        t0, c0 = time.perf_counter(), _cpu_s()
        renderer.render_pair(env, arrays, out, scene)
        times.append(time.perf_counter() - t0)
        cpu.append(_cpu_s() - c0)
    return {"pairs": len(pairs), "frames_per_clip": int(pairs[0].segment_length), "median_s": statistics.median(times),
            "max_s": max(times), "total_s": sum(times), "cpu_total_s": sum(cpu)}  # fmt: skip


def bench_pseudo_render(env: str, budget: int, preset_name: str = "cpu", overrides: tuple[str, ...] = ()) -> dict:
    """One session of ``budget`` oracle labels and its self-training fit, then the render worker's cost of the
    fit's pseudo-label sample (cold worker end to end; warm, per pair, against the session's query pairs)."""
    from app.render.pipeline import ClipRenderer, select_gl_backend
    from app.render.worker import run_seed, run_worker
    from learner.config import apply_overrides, preset
    from learner.loop import Learner
    from learner.teachers import make_teacher

    steps = max(4000, 2 * budget * 60)  # random actions only (no SAC updates): the fit is what matters
    cfg = apply_overrides(preset(preset_name, env), [
        "method=strapper", f"budget={budget}", f"queries_per_session={budget}", f"steps={steps}",
        f"seed_steps={steps}", "unsup_steps=0", "eval_every=0", *overrides])  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="pseudo_render_") as tmp:
        url, media = f"sqlite:///{tmp}/bench.db", Path(tmp, "media")
        engine = make_engine(url)
        migrate(engine)
        with Session(engine) as s:
            s.add(Run(id="bench", env=env, method="strapper", teacher="oracle", status="running", budget=budget))
            s.commit()
        teacher = OracleSQLTeacher(engine, "bench", env, cfg.loop.segment_length, make_teacher("oracle", 0))
        learner = Learner(cfg, teacher=teacher, sink=SQLSink(engine, "bench"))
        learner.run(steps)
        learner.ask()
        learner.collect()
        t0 = time.perf_counter()
        learner.train_reward()
        fit_s = time.perf_counter() - t0
        with Session(engine) as s:
            n_sample = len(s.exec(select(PseudoSample.pair_id)).all())
        t0, c0 = time.perf_counter(), _cpu_s()
        rendered = run_worker(url, media, max_pairs=n_sample)  # only the sample is pending: oracle pairs are not
        worker = {"pairs": rendered, "wall_s": time.perf_counter() - t0, "cpu_s": _cpu_s() - c0}
        with Session(engine) as s:
            sample = list(s.exec(select(Pair).join(PseudoSample, PseudoSample.pair_id == Pair.id)).scalars())
            queries = list(s.exec(select(Pair).where(Pair.run_id == "bench", Pair.render_status == "imported"))
                           .scalars())  # fmt: skip
            clip_bytes = sum(Path(media, p.left_clip).stat().st_size + Path(media, p.right_clip).stat().st_size
                             for p in sample if p.left_clip and p.right_clip)  # fmt: skip
            seed = run_seed(s.get(Run, "bench"))
        select_gl_backend()
        renderer = ClipRenderer()
        try:
            scene = dict.fromkeys(("left", "right"), renderer.scene_of_seed(env, seed))
            warm_sample = _render_warm(renderer, env, sample, scene, Path(tmp, "warm"))
            warm_queries = _render_warm(renderer, env, queries, scene, Path(tmp, "warm"))
        finally:
            renderer.close()
        engine.dispose()
    return {"env": env, "preset": preset_name, "labels": budget, "fit_s": fit_s, "sample_pairs": n_sample,
            "worker": worker, "sample_clip_bytes": clip_bytes, "warm_sample": warm_sample,
            "warm_queries": warm_queries}  # fmt: skip


@click.command("pseudo-render")
@click.option("--env", default="cartpole_swingup", show_default=True)
@click.option("--budget", type=click.IntRange(2, 1000), default=20, show_default=True,
              help="Oracle labels of the one session before the fit (strapper pseudo-labels 10× as many).")
@click.option("--preset", "preset_name", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override any config field.")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Also write DIR/pseudo_render.json.")
def pseudo_render_command(env, budget, preset_name, overrides, out) -> None:
    """What rendering a fit's pseudo-label sample costs the render worker."""
    r = bench_pseudo_render(env, budget, preset_name, tuple(overrides))
    w, ws, wq = r["worker"], r["warm_sample"], r["warm_queries"]
    click.echo(f"{env}: fit {r['fit_s']:.1f} s; its sample of {r['sample_pairs']} pairs: one cold worker "
               f"{w['wall_s']:.1f} s wall, {w['cpu_s']:.1f} s CPU ({w['wall_s'] / max(1, w['pairs']):.2f} s a pair); "
               f"{r['sample_clip_bytes'] / 1e6:.2f} MB of clips")  # fmt: skip
    click.echo(f"warm, per pair: pseudo-label pair {ws['median_s']:.3f} s median ({ws['frames_per_clip']} frames a "
               f"clip), query pair {wq['median_s']:.3f} s ({wq['frames_per_clip']} frames)")  # fmt: skip
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        Path(out, "pseudo_render.json").write_text(json.dumps(r, indent=2))
    click.echo(json.dumps(r))
