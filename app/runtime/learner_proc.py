"""The learner process of one run: ``python -m app.runtime.learner_proc RUN_ID --db URL --instance DIR``.

It builds the run's ``RunConfig`` from ``Run.config_json``, the SQL teacher (human, oracle or mixed,
following ``Run.teacher``) and the SQL metrics sink, takes the run's lease (a second learner for the
same run exits with ``EXIT_BUSY``), and runs ``Learner.resume(...).run(should_stop=...)``. A heartbeat
thread renews the lease and reports env steps / labels / "waiting for N labels" every few seconds.

SIGTERM or SIGINT (or the run leaving ``running``, or the lease lost) stops it after the current step,
with a checkpoint. At the end of its steps it marks the run ``finished``; on an exception it marks it
``failed`` with the traceback in ``Run.error`` (shown on the research page) and exits 1.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import click
from sqlalchemy import Engine, update
from sqlmodel import Session

from app.config import utcnow
from app.runtime.human_teacher import SQLTeacher
from app.store.engine import database_clock, make_engine, transact
from app.store.lease import HEARTBEAT_S, LeaseHeld, acquire, holder_id, note_resume, release, renew
from app.store.migrations import migrate
from app.store.models import Run
from app.store.runs import run_config
from app.store.sql_sink import SQLSink

EXIT_BUSY = 3  # another learner holds the run's lease
EXIT_FAILED = 1


def checkpoint_dir(instance: str | Path, run_id: str) -> Path:
    """Where a run's checkpoints live: ``<instance>/runs/<run_id>/checkpoints``."""
    return Path(instance) / "runs" / run_id / "checkpoints"


def make_teacher(engine: Engine, run: Run, cfg, undo_window_s: float, clock=utcnow) -> SQLTeacher:
    """The SQL teacher of a run; its oracle (for oracle/mixed mode) is ``cfg.loop.teacher``'s spec."""
    from learner.teachers import make_teacher as scripted

    lc = cfg.loop
    return SQLTeacher(
        engine,
        run.id,
        run.env,
        lc.segment_length,
        labels_wanted=max(1, int(raw_k(run))),
        undo_window_s=undo_window_s,
        clock=clock,
        oracle=scripted(lc.teacher, seed=lc.seed + 7),
        oracle_spec=f"scripted({lc.teacher})",
        seed=lc.seed + 11,
    )


def raw_k(run: Run) -> int:
    """Redundancy k of a run's pairs (``labels_wanted`` in its config, default 1)."""
    return int(json.loads(run.config_json or "{}").get("labels_wanted", 1))


def set_status(
    engine: Engine,
    run_id: str,
    status: str,
    error: str | None = None,
    only_from: tuple[str, ...] = ("running",),
) -> None:
    """Move the run to ``status`` if it is in one of ``only_from``."""
    transact(
        engine,
        lambda s: s.exec(
            update(Run)
            .where(Run.id == run_id, Run.status.in_(only_from))
            .values(status=status, error=error, updated_at=utcnow(), waiting_labels=0)
        ),
    )


class Heartbeat(threading.Thread):
    """Renews the lease and reports progress; sets ``stop`` when the lease is lost or the run stopped."""

    def __init__(self, engine: Engine, run_id: str, holder: str, sink: SQLSink, stop: threading.Event,
                 clock=utcnow):  # fmt: skip
        super().__init__(name="heartbeat", daemon=True)
        self.engine, self.run_id, self.holder, self.sink, self.stop = engine, run_id, holder, sink, stop
        self.clock = clock
        self.learner = None
        self.done = threading.Event()

    def run(self) -> None:
        last: tuple[float, int] | None = None  # (monotonic time, env steps) at the previous beat
        while not self.done.wait(HEARTBEAT_S):
            try:
                if not transact(self.engine, renew, self.run_id, self.holder, self.clock()):
                    print(
                        f"learner {self.holder}: lease of run {self.run_id} lost; stopping", file=sys.stderr
                    )
                    self.stop.set()
                with Session(self.engine) as s:
                    run = s.get(Run, self.run_id)
                    if run is None or run.status != "running":
                        self.stop.set()
                lr = self.learner
                if lr is not None:
                    now, steps = time.monotonic(), lr.step_count
                    pace = (steps - last[1]) / (now - last[0]) if last and now > last[0] else None
                    last = (now, steps)
                    self.sink.progress(steps, lr.labels_used, lr.outstanding, (lr.next_ask_step, pace))
            except Exception:  # noqa: BLE001 - a busy database must not kill the heartbeat
                traceback.print_exc()


def main(run_id: str, db_url: str, instance: str, undo_window_s: float = 20) -> int:
    """Run one run's learner until done, stopped or failed; returns the process exit code."""
    from learner.loop import Learner

    engine = make_engine(db_url)
    migrate(engine)
    clock = database_clock(engine, utcnow)  # leases by the database's time: hosts' clocks may differ
    holder = holder_id()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())  # finish the step, checkpoint, exit
    try:
        transact(engine, acquire, run_id, holder, clock())
    except LeaseHeld as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BUSY
    sink = SQLSink(engine, run_id, clock=clock)
    beat = Heartbeat(engine, run_id, holder, sink, stop, clock)
    beat.start()
    try:
        with Session(engine) as s:
            run = s.get(Run, run_id)
            if run is None:
                raise LookupError(f"unknown run {run_id}")
        cfg = run_config(run)
        teacher = make_teacher(engine, run, cfg, undo_window_s, clock)
        learner = Learner.resume(cfg, checkpoint_dir(instance, run_id), teacher=teacher, sink=sink)
        transact(engine, note_resume, run_id, holder, learner.step_count, learner.labels_used)
        sink.progress(learner.step_count, learner.labels_used, learner.outstanding)
        print(
            f"learner {holder}: run {run_id} from step {learner.step_count} with {learner.labels_used} "
            f"labels",
            file=sys.stderr,
            flush=True,
        )
        beat.learner = learner
        learner.run(should_stop=stop.is_set)
        sink.progress(learner.step_count, learner.labels_used, learner.outstanding)
        if learner.step_count >= cfg.loop.steps:
            set_status(engine, run_id, "finished")
        return 0
    except BaseException as exc:  # noqa: BLE001 - every crash is recorded on the run
        tb = traceback.format_exc()
        print(tb, file=sys.stderr, flush=True)
        set_status(
            engine,
            run_id,
            "failed",
            f"{type(exc).__name__}: {exc}\n\n{tb}"[-20000:],
            only_from=("running", "created", "stopped"),
        )
        return EXIT_FAILED
    finally:
        beat.done.set()
        beat.join(timeout=5)
        transact(engine, release, run_id, holder)
        engine.dispose()


@click.command("learner")
@click.argument("run_id")
@click.option("--db", "db_url", required=True, help="SQLAlchemy URL of the PrefLab database.")
@click.option("--instance", required=True, type=click.Path(file_okay=False), help="Instance folder.")
@click.option("--undo-seconds", default=20.0, show_default=True, help="Labels are used once this old.")
def learner_command(run_id: str, db_url: str, instance: str, undo_seconds: float) -> None:
    """Run the learner of RUN_ID (the supervisor starts one per running run)."""
    sys.exit(main(run_id, db_url, instance, undo_seconds))


if __name__ == "__main__":
    learner_command()
