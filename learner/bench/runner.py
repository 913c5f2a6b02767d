"""Where benchmark tasks run: one small interface, a local process pool behind it by default.

A task is a picklable callable and its arguments; ``Runner.run`` yields ``(key, result)`` as tasks
finish, with an ``Exception`` as the result of a task that failed (the sweep goes on and the caller
writes what finished). Each worker process uses one torch thread: on a 2-core machine two workers
with one thread each beat one worker with two (intra-op threads spin when the cores are shared).
Another engine goes behind the same ``run`` without touching the tasks: ``ray_runner.RayRunner``
(``--ray``) runs them on a Ray cluster.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Protocol

from learner.bench.task import Task, unwrap


class Runner(Protocol):
    """Runs tasks ``(key, fn, args)``; yields ``(key, fn(*args) or the exception it raised)``."""

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Hashable, Any]]: ...


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(*unwrap(args))


class Serial:
    """Every task in this process, in order (tests, ``--jobs 1``)."""

    def __init__(self, threads: int = 1):
        self.threads = threads

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Hashable, Any]]:
        _init_worker(self.threads)
        for key, fn, args in tasks:
            try:
                yield key, fn(*unwrap(args))
            except Exception as exc:  # noqa: BLE001 - the caller reports it with the task's key
                yield key, exc


class LocalPool:
    """``workers`` processes (spawned: no forked torch state), ``threads`` torch threads each."""

    def __init__(self, workers: int | None = None, threads: int = 1):
        self.workers = workers or max(1, (os.cpu_count() or 1) // threads)
        self.threads = threads

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Hashable, Any]]:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(self.threads,)) as ex:  # fmt: skip
            todo = iter(tasks)
            running: dict[Future, Hashable] = {}

            def submit_one() -> bool:
                item = next(todo, None)
                if item is None:
                    return False
                key, fn, args = item
                running[ex.submit(_call, fn, args)] = key
                return True

            # Keep a few tasks queued per worker, not the whole sweep: results stream back in order of finish.
            for _ in range(2 * self.workers):
                if not submit_one():
                    break
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    key = running.pop(fut)
                    exc = fut.exception()
                    yield key, (exc if exc is not None else fut.result())
                    submit_one()


def make_runner(jobs: int, ray: str | None = None) -> Runner:
    """``Serial`` for one job, else a ``LocalPool`` of ``jobs`` processes (0: one per core); with ``ray``
    ("local", "auto" or an address) a ``RayRunner`` instead."""
    if ray is not None:
        from learner.bench.ray_runner import RayRunner

        return RayRunner(None if ray == "local" else ray)
    return Serial() if jobs == 1 else LocalPool(jobs or None)
