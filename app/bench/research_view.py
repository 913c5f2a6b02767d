"""The research view's two budgets (issue 26): strips cost the learner ≤ 5 % of a session's fit, and the
review of labels pages through 10,000 answers with the sort in SQL.

``preflab bench strips``: a real ``Learner`` under the app's oracle setup (``OracleSQLTeacher`` and
``SQLSink`` on a temp SQLite file, what ``preflab serve --teacher oracle`` runs) steps its random seed steps,
then runs feedback sessions by hand: each session's answers come in, the next session is asked (its pairs are
pending, as under people with ``ask_early``), and ``Learner.train_reward`` fits. The learner's own timings
split each fit's time into the beliefs (forward passes over labeled + pending pairs, ``timings["beliefs"]``),
their SQL write (``timings["beliefs_write"]``), for self-training methods the pseudo-label sample (20 kept pairs
drawn, cut and run forward, ``timings["pseudo_sample"]``) and its SQL write (payloads compressed, pairs and rows
inserted, ``timings["pseudo_sample_write"]``), and the rest (the fit, relabeling, held-out accuracy).

``preflab bench review``: ``make_review_db`` writes a run with N answered pairs (payloads as big as
walker's, 5 annotators, 1 % gold, beliefs of two fits as the learner keeps them) and every sort is timed on
the first and the last page.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import click
import numpy as np
from sqlalchemy import insert, select
from sqlmodel import Session

from app.runtime.human_teacher import OracleSQLTeacher
from app.store.beliefs import encode_strips
from app.store.engine import make_engine, transact
from app.store.migrations import migrate
from app.store.models import Annotator, Label, Pair, PairBelief, Run
from app.store.payload import encode_payload
from app.store.review import SORTS, ReviewQuery, review
from app.store.sql_sink import SQLSink

#: The issue's bound: strips may cost the learner at most this share of a session's fit.
STRIP_BUDGET = 0.05


def bench_strips(env: str, method: str, budget: int, sessions: int, preset_name: str = "cpu",
                 overrides: tuple[str, ...] = ()) -> dict:  # fmt: skip
    """One learner, ``sessions`` feedback sessions of ``budget / sessions`` pairs: per session the labels
    fitted, pairs pending, and seconds of fit, beliefs and their write."""
    from learner.config import apply_overrides, preset
    from learner.loop import Learner
    from learner.teachers import make_teacher

    q = max(1, budget // sessions)
    steps = max(4000, 2 * q * 60)  # every segment distinct enough; random actions only (no SAC updates)
    cfg = apply_overrides(preset(preset_name, env), [
        f"method={method}", f"budget={budget + q}", f"queries_per_session={q}", f"steps={steps}",
        f"seed_steps={steps}", "unsup_steps=0", "eval_every=0", *overrides])  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        engine = make_engine(f"sqlite:///{tmp}/strips.db")
        migrate(engine)
        with Session(engine) as s:
            s.add(Run(id="bench", env=env, method=method, teacher="oracle", status="running", budget=budget))
            s.commit()
        teacher = OracleSQLTeacher(engine, "bench", env, cfg.loop.segment_length, make_teacher("oracle", 0))
        learner = Learner(cfg, teacher=teacher, sink=SQLSink(engine, "bench"))
        learner.run(steps)
        rows = []
        learner.ask()
        for _ in range(sessions):
            learner.collect()
            learner.ask()  # the next session waits for its answers while this one is fitted
            before = dict(learner.timings)
            t0 = time.perf_counter()
            learner.train_reward()
            total = time.perf_counter() - t0
            spent = {k: learner.timings.get(k, 0.0) - before.get(k, 0.0)
                     for k in ("beliefs", "beliefs_write", "pseudo_sample", "pseudo_sample_write")}  # fmt: skip
            strips, write = spent["beliefs"], spent["beliefs_write"]
            pseudo, pseudo_write = spent["pseudo_sample"], spent["pseudo_sample_write"]
            fit = total - strips - write - pseudo - pseudo_write
            rows.append({"labels": len(learner.labels), "pending": learner.outstanding, "fit_s": fit,
                         "strips_s": strips, "write_s": write, "strips_ratio": strips / fit,
                         "with_write_ratio": (strips + write) / fit, "pseudo_s": pseudo, "pseudo_write_s": pseudo_write,
                         "pseudo_ratio": (pseudo + pseudo_write) / fit})  # fmt: skip
        engine.dispose()
    return {"env": env, "method": method, "preset": preset_name, "sessions": rows,
            "max_strips_ratio": max(r["strips_ratio"] for r in rows),
            "max_with_write_ratio": max(r["with_write_ratio"] for r in rows),
            "max_pseudo_ratio": max(r["pseudo_ratio"] for r in rows)}  # fmt: skip


def make_review_db(url: str, n_labels: int, seed: int = 0, annotators: int = 5, steps: int = 50) -> list[str]:
    """A run ``review`` of ``n_labels`` pairs answered once each (walker-sized payloads, one of each 100 with a
    gold copy, beliefs of fits 1 and 2, every 37th answer wrong on purpose); returns the pair ids."""
    rng = np.random.default_rng(seed)
    engine = make_engine(url)
    migrate(engine)
    start = datetime(2026, 12, 12, tzinfo=timezone.utc)
    arrays = {f"{side}_{k}": rng.standard_normal(shape).astype(dtype)
              for side in ("left", "right") for k, shape, dtype in
              (("obs", (steps, 24), np.float32), ("actions", (steps, 6), np.float32),
               ("true_rewards", (steps,), np.float32), ("states", (steps, 18), np.float64))}  # fmt: skip
    blob = encode_payload(arrays)
    ids = [f"review-{i:06d}" for i in range(n_labels)]
    p_left = rng.uniform(0, 1, n_labels)
    with Session(engine) as s:
        s.add(Run(id="review", env="walker_walk", method="strapper", teacher="human", status="running",
                  budget=n_labels))  # fmt: skip
        s.add_all([Annotator(name=f"ann{i}", role="annotator") for i in range(annotators)])
        s.commit()
        who = sorted(s.exec(select(Annotator.id)).scalars())

    def write(s: Session) -> None:
        s.execute(insert(Pair), [
            {"id": pid, "run_id": "review", "env": "walker_walk", "segment_length": steps, "payload": blob,
             "tags": [], "meta": {}, "created_at": start + timedelta(seconds=i), "render_status": "ready",
             "labels_wanted": 1, "labels_count": 1, "left_clip": "a.mp4", "right_clip": "b.mp4"}
            for i, pid in enumerate(ids)])  # fmt: skip
        s.execute(insert(Pair), [
            {"id": f"gold-{pid}", "run_id": "review", "env": "walker_walk", "segment_length": steps,
             "payload": blob, "tags": ["gold"], "meta": {"teacher": "gold"}, "created_at": start,
             "render_status": "ready", "labels_wanted": 0, "gold_answer": "left", "gold_of": pid}
            for pid in ids[::100]])  # fmt: skip
        right = p_left > 0.5
        s.execute(insert(Label), [
            {"pair_id": pid, "annotator_id": who[i % len(who)], "source": "human", "swapped": bool(i % 2),
             "choice": "left" if right[i] != (i % 37 == 0) else "right", "created_at": start + timedelta(seconds=i),
             "response_ms": 2000, "excluded": False}
            for i, pid in enumerate(ids)])  # fmt: skip
        strips = encode_strips(np.zeros((2, steps)), np.zeros((2, steps)))
        for fit in (1, 2):
            s.execute(insert(PairBelief), [
                {"run_id": "review", "pair_id": pid, "fit": fit, "env_step": 1000 * fit, "p_left": float(p_left[i]),
                 "p_std": float(rng.uniform(0, 0.3)), "steps": steps, "strips": strips, "created_at": start}
                for i, pid in enumerate(ids)])  # fmt: skip

    transact(engine, write)
    engine.dispose()
    return ids


def bench_review(url: str, repeats: int = 5, per_page: int = 50) -> dict:
    """Median milliseconds of one review page (first and last) per sort, the count included."""
    engine = make_engine(url)
    out: dict[str, dict[str, float]] = {}
    with Session(engine) as s:
        total = review(s, ReviewQuery("review", per_page=1))["total"]
        last = max(1, -(-total // per_page))
        for sort in SORTS:
            out[sort] = {}
            for name, page in (("first_page_ms", 1), ("last_page_ms", last)):
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    review(s, ReviewQuery("review", sort, page=page, per_page=per_page))
                    times.append((time.perf_counter() - t0) * 1000)
                out[sort][name] = statistics.median(times)
        t0 = time.perf_counter()
        review(s, ReviewQuery("review", "disagreement", annotator="ann3", gold="no", per_page=per_page))
        out["filtered_disagreement_ms"] = {"first_page_ms": (time.perf_counter() - t0) * 1000}
    engine.dispose()
    return {"labels": total, "per_page": per_page, "pages": last, "sorts": out}


@click.command("strips")
@click.option("--env", default="walker_walk", show_default=True)
@click.option("--methods", default="pebble,strapper", show_default=True, help="Comma-separated methods.")
@click.option("--budgets", default="100,500", show_default=True, help="Comma-separated label budgets.")
@click.option("--sessions", type=click.IntRange(1, 100), default=5, show_default=True)
@click.option("--preset", "preset_name", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override any config field.")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Also write DIR/strips.json.")
def strips_command(env, methods, budgets, sessions, preset_name, overrides, out) -> None:
    """What the learner's strips and P cost after each fit, against the fit (issue 26: at most 5 %)."""
    results = []
    for method in [m for m in methods.split(",") if m]:
        for budget in [int(b) for b in budgets.split(",") if b]:
            r = bench_strips(env, method, budget, sessions, preset_name, tuple(overrides))
            results.append({"budget": budget, **r})
            for row in r["sessions"]:
                click.echo(f"{method} budget {budget}: {row['labels']} labels + {row['pending']} pending: fit "
                           f"{row['fit_s']:.2f} s, strips {row['strips_s'] * 1000:.1f} ms ({row['strips_ratio']:.2%}), "
                           f"+ SQL write {row['write_s'] * 1000:.1f} ms ({row['with_write_ratio']:.2%}); pseudo-label "
                           f"sample {row['pseudo_s'] * 1000:.1f} ms + SQL write {row['pseudo_write_s'] * 1000:.1f} ms "
                           f"({row['pseudo_ratio']:.2%})")  # fmt: skip
    worst = max(r["max_with_write_ratio"] for r in results)
    pseudo = max(r["max_pseudo_ratio"] for r in results)
    click.echo(f"worst session: strips + write = {worst:.2%} of the fit (budget {STRIP_BUDGET:.0%}); "
               f"pseudo-label sample + write = {pseudo:.2%}")  # fmt: skip
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        Path(out, "strips.json").write_text(json.dumps(results, indent=2))


@click.command("review")
@click.option("--labels", type=click.IntRange(1, 1_000_000), default=10_000, show_default=True)
@click.option("--db", "db_url", default=None, help="SQLAlchemy URL to fill (default: a temp SQLite file).")
@click.option("--repeats", type=click.IntRange(1, 100), default=5, show_default=True)
def review_command(labels, db_url, repeats) -> None:
    """Time the review of labels (every sort, first and last page) on a database of LABELS answers."""
    with tempfile.TemporaryDirectory() as tmp:
        url = db_url or f"sqlite:///{tmp}/review.db"
        t0 = time.perf_counter()
        make_review_db(url, labels)
        click.echo(f"{labels:,} answers written in {time.perf_counter() - t0:.1f} s ({url})")
        r = bench_review(url, repeats)
    for sort, row in r["sorts"].items():
        click.echo(f"{sort}: " + ", ".join(f"{k} {v:.1f}" for k, v in row.items()))
    click.echo(json.dumps(r))
