"""The render worker process: claims pending pairs from SQL under an expiring lease, renders both clips
and marks the pair ready, keeping ``render_ahead`` pairs ready beyond those annotators hold.

Pairs nobody labels (``labels_wanted = 0``: pseudo-label samples, oracle pairs a researcher asked to see)
are rendered for researchers: after every pair people wait for, of any run, and also while the
render-ahead budget is full (they are not part of it). A person's pair arriving meanwhile waits at most
for the one research pair in hand.

Status: pending -> rendering (leased to one worker) -> ready | failed. A worker that dies mid-render
leaves its lease to run out; the next worker's claim takes the pair again (RELIABILITY 10-11).
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path

import click
from sqlalchemy import and_, case, func, or_, select, update
from sqlalchemy.orm import aliased
from sqlmodel import Session

from app.config import utcnow
from app.store.clips import clips_in_database
from app.store.clips import store as store_clips
from app.store.engine import database_clock, make_engine, transact
from app.store.models import Pair, Run
from app.store.payload import decode_payload
from app.store.runs import run_config

CANDIDATES = 8
#: Pairs only researchers watch: nobody labels them (gold copies are born ready, never pending).
RESEARCH = Pair.labels_wanted == 0


def default_worker_id() -> str:
    """``host:pid``: unique among live workers, and says where to look when a lease goes stale."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class WorkerConfig:
    """How one render worker behaves."""

    lease_s: float = 60.0
    """A claim's lifetime; a pair renders in 1-3 s here, so only a dead worker's lease runs out."""
    render_ahead: int = 4
    """K: ready pairs kept beyond those annotators hold; at 2 s per label K=4 covers 8 s of slack."""
    poll_s: float = 0.5
    """Sleep between queue checks when there is nothing to do."""
    max_attempts: int = 3
    """Claims per pair before it is marked failed (a pair that kills its worker must not loop)."""
    worker_id: str = field(default_factory=default_worker_id)
    """Written to ``render_worker`` so a lease says who holds it."""


def _running_runs():
    # Only running runs' pairs are served (app.store.assign): a stopped run's pairs neither fill the
    # render-ahead budget nor go before a running run's, or a run started after another was stopped
    # would wait for pairs nobody can be given.
    return Pair.run_id.in_(select(Run.id).where(Run.status == "running"))


_READY = aliased(Pair, name="ready")


def _rendered_runs(now: datetime, ahead: int):
    # Running runs, and campaigns being imported until ``ahead`` of their pairs are ready: those are ready
    # the moment the campaign opens, and a 100,000-pair import neither fills the budget (ready_backlog
    # counts running runs only) nor gets rendered whole ahead of a live run's pairs.
    ready = (select(func.count()).select_from(_READY)
             .where(_READY.run_id == Run.id, _READY.render_status == "ready").scalar_subquery())  # fmt: skip
    importing = and_(Run.importing_until >= now, ready < ahead)
    return Pair.run_id.in_(select(Run.id).where(or_(Run.status == "running", importing)))


def _claimable(now: datetime, max_attempts: int, ahead: int, research_only: bool = False):
    expired = and_(Pair.render_status == "rendering", Pair.render_lease_until < now)
    # A research pair's run may have ended: a researcher still watches it (a finished run's last sample).
    whose = RESEARCH if research_only else or_(_rendered_runs(now, ahead), RESEARCH)
    return and_(or_(Pair.render_status == "pending", expired), Pair.render_attempts < max_attempts, whose)


def claim_pair(
    session: Session, worker: str, now: datetime, lease_s: float, max_attempts: int = 3, ahead: int = 4,
    research_only: bool = False,
) -> str | None:  # fmt: skip
    """Lease the oldest pending (or expired) pair people wait for to ``worker``, else the oldest research pair
    (only those with ``research_only``); one conditional UPDATE decides who wins. A campaign being imported
    offers pairs while fewer than ``ahead`` of its pairs are ready."""
    wanted = (
        select(Pair.id)
        .where(_claimable(now, max_attempts, ahead, research_only))
        .order_by(case((RESEARCH, 1), else_=0), Pair.created_at, Pair.id)
        .limit(CANDIDATES)
    )
    if session.get_bind().dialect.name == "postgresql":
        wanted = wanted.with_for_update(skip_locked=True)
    until = now + timedelta(seconds=lease_s)
    for pair_id in session.exec(wanted).scalars().all():
        won = session.exec(
            update(Pair)
            .where(Pair.id == pair_id, _claimable(now, max_attempts, ahead, research_only))
            .values(
                render_status="rendering",
                render_lease_until=until,
                render_worker=worker,
                render_attempts=Pair.render_attempts + 1,
            )
        ).rowcount
        if won == 1:
            return pair_id
    return None


def fail_exhausted(session: Session, now: datetime, max_attempts: int) -> int:
    """Mark failed the pairs whose lease ran out on their last allowed attempt; returns how many."""
    return session.exec(
        update(Pair)
        .where(
            Pair.render_status == "rendering",
            Pair.render_lease_until < now,
            Pair.render_attempts >= max_attempts,
        )
        .values(
            render_status="failed",
            render_lease_until=None,
            render_error=func.coalesce(Pair.render_error, "worker died while rendering"),
        )
    ).rowcount


def ready_backlog(session: Session, now: datetime) -> int:
    """Ready pairs of running runs that still want labels and that no annotator holds right now."""
    free = or_(Pair.reserved_by.is_(None), Pair.reserved_until < now)
    return session.exec(
        select(func.count())
        .select_from(Pair)
        .where(Pair.render_status == "ready", Pair.labels_count < Pair.labels_wanted, free, _running_runs())
    ).scalar_one()


def finish_pair(session: Session, pair_id: str, worker: str, clips: dict[str, str | None], fps: int,
                media_dir: str | Path | None = None, store: list[str] = ()) -> bool:  # fmt: skip
    """Record the clips and mark the pair ready, if ``worker`` still holds its lease; the clip files named
    in ``store`` go into the database in the same transaction (``app.store.clips``)."""
    won = (
        session.exec(
            update(Pair)
            .where(Pair.id == pair_id, Pair.render_status == "rendering", Pair.render_worker == worker)
            .values(render_status="ready", render_lease_until=None, render_error=None, fps=fps, **clips)
        ).rowcount
        == 1
    )
    if won and store:
        store_clips(session, Path(media_dir), list(store))
    return won


def fail_pair(session: Session, pair_id: str, worker: str, error: str, max_attempts: int) -> None:
    """After a render error: back to pending for another try, or failed once attempts are used up."""
    status = case((Pair.render_attempts >= max_attempts, "failed"), else_="pending")
    session.exec(
        update(Pair)
        .where(Pair.id == pair_id, Pair.render_status == "rendering", Pair.render_worker == worker)
        .values(render_status=status, render_lease_until=None, render_error=error[-2000:])
    )


def run_worker(
    db_url: str,
    media_dir: str | Path,
    config: WorkerConfig | None = None,
    render_config=None,
    stop: threading.Event | None = None,
    clock: Callable[[], datetime] = utcnow,
    max_pairs: int | None = None,
) -> int:
    """Render pairs until SIGTERM/SIGINT, ``stop`` or ``max_pairs``; returns how many it rendered."""
    from app.render.pipeline import ClipRenderer, select_gl_backend, sweep_temps

    cfg = config or WorkerConfig()
    stop = stop or threading.Event()
    # The signal handler only flips a flag: Event.set takes the Event's lock, and a second SIGTERM
    # landing inside the first handler's set (or in this thread's Event.wait) deadlocked a worker.
    signalled = [False]
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: signalled.__setitem__(0, True))  # finish the pair in hand, then leave

    def stopping() -> bool:
        return signalled[0] or stop.is_set()

    select_gl_backend()
    engine = make_engine(db_url)
    if clock is utcnow:  # render leases by the database's time: hosts' clocks may differ
        clock = database_clock(engine, utcnow)
    Path(media_dir).mkdir(parents=True, exist_ok=True)
    sweep_temps(Path(media_dir))
    done = 0
    renderer = ClipRenderer(render_config)  # one GL context per env for the worker's whole life
    try:
        while not stopping() and (max_pairs is None or done < max_pairs):
            pair_id = transact(engine, next_claim, cfg, clock())
            if pair_id is None:
                nap_until = time.monotonic() + cfg.poll_s
                while not stopping() and time.monotonic() < nap_until:
                    time.sleep(min(0.05, cfg.poll_s))
                continue
            with Session(engine) as session:  # read the payload, then let go of the database
                pair = session.get(Pair, pair_id)
                env_name, blob, scene = pair.env, pair.payload, pair.scene
                seed = run_seed(session.get(Run, pair.run_id)) if scene is None else None
            try:
                if scene is None:  # a learner's pair: drawn in the scene of the seed its env was made with
                    scene = dict.fromkeys(("left", "right"), renderer.scene_of_seed(env_name, seed))
                clips = renderer.render_pair(env_name, decode_payload(blob), Path(media_dir), scene)
            except Exception:  # a bad payload or ffmpeg error fails this pair, not the worker
                transact(engine, fail_pair, pair_id, cfg.worker_id, traceback.format_exc(), cfg.max_attempts)
                continue
            keep = [n for n in clips.values() if n] if clips_in_database(engine) else []
            if transact(engine, finish_pair, pair_id, cfg.worker_id, clips, renderer.config.fps, media_dir, keep):
                done += 1
    finally:
        renderer.close()
        engine.dispose()
    return done


def run_seed(run: Run | None) -> int:
    """The seed a run's learner made its env with (``loop.seed``): Meta-World places its object by it."""
    try:
        return run_config(run).loop.seed if run is not None else 0
    except (ValueError, TypeError, KeyError):  # a config no learner could start from: it asked no pairs
        return 0


def next_claim(session: Session, cfg: WorkerConfig, now: datetime) -> str | None:
    """Fail exhausted leases, then claim a pair; only a research pair while K ready pairs already wait for
    annotators."""
    fail_exhausted(session, now, cfg.max_attempts)
    full = ready_backlog(session, now) >= cfg.render_ahead
    return claim_pair(session, cfg.worker_id, now, cfg.lease_s, cfg.max_attempts, cfg.render_ahead, research_only=full)


@click.command("render-worker")
@click.option("--db", "db_url", required=True, help="SQLAlchemy URL of the PrefLab database.")
@click.option("--media", "media_dir", required=True, type=click.Path(file_okay=False), help="Media folder.")
@click.option("--lease", "lease_s", default=WorkerConfig.lease_s, show_default=True, help="Lease seconds.")
@click.option(
    "--ahead",
    "render_ahead",
    default=WorkerConfig.render_ahead,
    show_default=True,
    help="Ready pairs to keep beyond those being viewed (K).",
)
@click.option("--poll", "poll_s", default=WorkerConfig.poll_s, show_default=True, help="Idle poll seconds.")
def worker_command(db_url: str, media_dir: str, lease_s: float, render_ahead: int, poll_s: float) -> None:
    """Run one render worker until SIGTERM."""
    n = run_worker(db_url, media_dir, WorkerConfig(lease_s=lease_s, render_ahead=render_ahead, poll_s=poll_s))
    click.echo(f"rendered {n} pairs")


if __name__ == "__main__":
    worker_command()
