"""Starts and stops the app's worker processes: one learner per running run, and the render workers.

The supervisor is a thread of ``preflab serve``. Every ``poll_s`` it reads the runs table:

- a run in ``running`` without a live learner gets one: ``python -m app.runtime.learner_proc RUN_ID``
  (a campaign, ``Run.campaign``, never does: its pairs come from a file);
  its output goes to ``<instance>/runs/<run_id>/learner.log``;
- a run that left ``running`` (a researcher pressed Stop) has its learner sent SIGTERM: it finishes
  the step, checkpoints and exits;
- a learner that died without saying why (kill -9, OOM, segfault: it had no chance to mark its run
  failed) has its lease released and is restarted from its last checkpoint, with a growing delay;
  after ``max_restarts`` deaths the run is marked failed with the log's tail;
- a learner that exited 1 has marked its run failed itself (traceback in ``Run.error``): no restart;
- a learner that exited ``EXIT_BUSY`` found the run leased by another live learner (another
  ``preflab serve`` on the same database, or one whose lease has not expired yet): tried again later.

Render workers (``python -m app.render.worker``) are kept at ``render_workers`` processes.
Children get ``PR_SET_PDEATHSIG`` (Linux), so even a kill -9 of the supervisor leaves no orphans;
``stop()`` sends SIGTERM to all of them and waits, SIGKILL after ``grace_s``.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select
from sqlmodel import Session

from app.runtime.learner_proc import EXIT_BUSY, EXIT_FAILED, set_status
from app.store.engine import make_engine, transact
from app.store.lease import holder_id, release
from app.store.models import Run

ROOT = Path(__file__).resolve().parents[2]


def die_with_parent(nice: int = 0) -> None:  # pragma: no cover - runs in the child between fork and exec
    if nice:
        os.nice(nice)  # here, not after Popen: the threads the child makes later inherit it
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    os.setpgid(0, 0)  # own process group: a Ctrl-C in the terminal reaches only serve, which stops us


def spawn(args: list[str], log: Path, env: dict[str, str] | None = None, nice: int = 0) -> subprocess.Popen:
    """Start ``python -m ...args`` writing stdout+stderr to ``log``, tied to this process's life."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=str(ROOT),
            env={**os.environ, **(env or {})},
            preexec_fn=(lambda: die_with_parent(nice)) if sys.platform.startswith("linux") else None,
        )


@dataclass
class Child:
    """One supervised process and its restart bookkeeping."""

    proc: subprocess.Popen
    started: float = field(default_factory=time.monotonic)
    stopping: bool = False


@dataclass
class Supervisor:
    """Keeps one learner per running run and ``render_workers`` render workers alive."""

    db_url: str
    instance: Path
    media_dir: Path
    render_workers: int = 1
    render_ahead: int = 4
    """Ready pairs the render workers keep beyond those annotators hold (the whole deployment's spare)."""
    undo_seconds: float = 20.0
    poll_s: float = 1.0
    grace_s: float = 60.0
    max_restarts: int = 5
    learner_nice: int = 10
    """Niceness of learners: training is batch work, while pages and render workers keep people waiting."""
    run_learners: bool = True
    """Start learners for running runs (False: a ``--role render`` process keeps render workers only)."""
    log: callable = print  # type: ignore[valid-type]
    learners: dict[str, Child] = field(default_factory=dict)
    workers: list[Child] = field(default_factory=list)
    deaths: dict[str, int] = field(default_factory=dict)
    not_before: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        self.instance = Path(self.instance)
        self.engine = make_engine(self.db_url)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # ----- lifecycle -----

    def start(self) -> None:
        """Start the watching thread (and the children it decides on)."""
        self._thread = threading.Thread(target=self._loop, name="supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """SIGTERM every child, wait up to ``grace_s`` (then SIGKILL); no process is left behind."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.poll_s * 5 + 5)
        with self._lock:
            children = [*self.learners.values(), *self.workers]
            for c in children:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + self.grace_s
            for c in children:
                try:
                    c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait()
            for run_id, c in self.learners.items():  # a killed learner's lease: free it now
                transact(self.engine, release, run_id, holder_id(c.proc.pid))
            self.learners.clear()
            self.workers.clear()
        self.engine.dispose()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as exc:  # noqa: BLE001 - a busy database must not end supervision
                self.log(f"supervisor: {type(exc).__name__}: {exc}")
            self._stop.wait(self.poll_s)

    # ----- one look at the world -----

    def tick(self) -> None:
        """Reconcile children with the runs table once."""
        with Session(self.engine) as s:
            # A campaign is labeled from a file: no learner to start (or stop) for it.
            learning = select(Run.id).where(Run.status == "running", Run.campaign.is_not(True))
            running = set(s.exec(learning).scalars())
        with self._lock:
            if self._stop.is_set():
                return
            self._reap_learners()
            now = time.monotonic()
            for run_id in sorted(running - set(self.learners) if self.run_learners else ()):
                if now >= self.not_before.get(run_id, 0):
                    self._start_learner(run_id)
            for run_id, c in self.learners.items():
                if run_id not in running and not c.stopping and c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
                    c.stopping = True
                    self.log(f"run {run_id}: stopping its learner (pid {c.proc.pid})")
            self._keep_workers()

    def learner_log(self, run_id: str) -> Path:
        return self.instance / "runs" / run_id / "learner.log"

    def _start_learner(self, run_id: str) -> None:
        proc = spawn(
            [
                "app.runtime.learner_proc",
                run_id,
                "--db",
                self.db_url,
                "--instance",
                str(self.instance),
                "--undo-seconds",
                str(self.undo_seconds),
            ],
            self.learner_log(run_id),
            nice=self.learner_nice,
        )
        self.learners[run_id] = Child(proc)
        self.log(f"run {run_id}: learner started (pid {proc.pid}, log {self.learner_log(run_id)})")

    def _reap_learners(self) -> None:
        for run_id, c in list(self.learners.items()):
            code = c.proc.poll()
            if code is None:
                continue
            del self.learners[run_id]
            if code == 0 or c.stopping:
                self.deaths.pop(run_id, None)
                continue
            if code == EXIT_BUSY:
                self.not_before[run_id] = time.monotonic() + 5.0
                self.log(f"run {run_id}: another learner holds its lease; trying again in 5 s")
                continue
            if code == EXIT_FAILED:
                self.log(
                    f"run {run_id}: learner failed; traceback on the research page and in "
                    f"{self.learner_log(run_id)}"
                )
                continue
            # Died without a word (signal, OOM): free its lease, restart from the checkpoint.
            transact(self.engine, release, run_id, holder_id(c.proc.pid))
            n = self.deaths[run_id] = self.deaths.get(run_id, 0) + 1
            how = f"signal {-code}" if code < 0 else f"exit code {code}"
            if n > self.max_restarts:
                tail = _tail(self.learner_log(run_id))
                set_status(
                    self.engine, run_id, "failed", f"learner died ({how}) {n} times; last log lines:\n{tail}"
                )
                self.log(f"run {run_id}: learner died ({how}) {n} times; marked failed")
                continue
            delay = min(30.0, 0.5 * 2 ** (n - 1))
            self.not_before[run_id] = time.monotonic() + delay
            self.log(f"run {run_id}: learner died ({how}); restarting from its checkpoint in {delay:.1f} s")

    def _keep_workers(self) -> None:
        alive = [w for w in self.workers if w.proc.poll() is None]
        for w in self.workers:
            if w.proc.poll() is not None and not w.stopping:
                self.log(f"render worker pid {w.proc.pid} exited ({w.proc.returncode}); starting another")
        self.workers = alive
        while len(self.workers) < self.render_workers:
            n = len(self.workers)
            proc = spawn(
                ["app.render.worker", "--db", self.db_url, "--media", str(self.media_dir),
                 "--ahead", str(self.render_ahead)],  # fmt: skip
                self.instance / "logs" / f"render-{n}.log",
            )
            self.workers.append(Child(proc))

    # ----- for tests and the CLI -----

    def pids(self) -> dict[str, int]:
        """Live children: ``{run_id: pid}`` plus ``render-<i>`` entries."""
        with self._lock:
            out = {r: c.proc.pid for r, c in self.learners.items() if c.proc.poll() is None}
            out.update(
                {f"render-{i}": w.proc.pid for i, w in enumerate(self.workers) if w.proc.poll() is None}
            )
            return out


def _tail(path: Path, n: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"
