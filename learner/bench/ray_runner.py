"""Benchmark tasks as Ray tasks, behind the same ``Runner`` interface as the local process pool.

``RayRunner()`` starts a local Ray for the sweep and stops it after; ``RayRunner("auto")`` or an
address (``HOST:6379``, ``ray://HOST:10001``) joins a running cluster, whose nodes need the same
PrefLab installed (``pip install -e .[ray]``). Nothing relies on a shared filesystem: arguments
wrapped in ``Shared`` (a segment pool) are put into Ray's object store once and handed to every task
that uses them, and results come back through Ray. Ray is an optional extra: this module imports it
only when a sweep runs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Hashable, Iterable, Iterator
from typing import Any

from learner.bench.task import Shared, Task


def _call(threads: int, fn: Callable[..., Any], *args: Any) -> Any:
    import torch

    torch.set_num_threads(threads)  # one torch thread per CPU Ray gives the task, as in the local pool
    return fn(*args)


def _cause(exc: BaseException) -> Exception:
    """The task's own exception where Ray kept it (a ValueError, not RayTaskError's wrapper)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, Exception) else exc if isinstance(exc, Exception) else RuntimeError(str(exc))


class RayRunner:
    """Each task a Ray task with ``threads`` CPUs; ``address`` None starts a local Ray."""

    ships_data = True  # tasks get their data through the object store, not a path on this host

    def __init__(self, address: str | None = None, threads: int = 1, num_cpus: int | None = None):
        self.address = address
        self.threads = threads
        self.num_cpus = num_cpus  # a local Ray's CPUs (None: all of this machine's)

    def _init(self):
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError("--ray needs Ray: pip install -e '.[ray]'") from exc
        if ray.is_initialized():
            return ray, False
        kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
        if self.address is None:
            kwargs["num_cpus"] = self.num_cpus
        ray.init(address=self.address, **kwargs)
        return ray, True

    def run(self, tasks: Iterable[Task]) -> Iterator[tuple[Hashable, Any]]:
        todo = iter(tasks)
        first = next(todo, None)
        if first is None:
            return
        ray, started = self._init()
        try:
            remote = ray.remote(num_cpus=self.threads, max_retries=0)(_call)
            refs: dict[int, Any] = {}  # id(Shared) -> its object ref: each shipped once per sweep

            def ship(arg: Any) -> Any:
                if not isinstance(arg, Shared):
                    return arg
                if id(arg) not in refs:
                    refs[id(arg)] = (arg, ray.put(arg.value))  # keep arg alive so its id stays unique
                return refs[id(arg)][1]  # a top-level ref: Ray hands the task the value

            running: dict[Any, Hashable] = {}

            def submit(item: Task) -> None:
                key, fn, args = item
                running[remote.remote(self.threads, fn, *[ship(a) for a in args])] = key

            # A bounded window: results stream back in order of finish, and a stopped sweep has not
            # queued the rest.
            window = max(2, 2 * int(ray.cluster_resources().get("CPU", 1) // self.threads))
            submit(first)
            for _ in range(window - 1):
                item = next(todo, None)
                if item is None:
                    break
                submit(item)
            while running:
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    key = running.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - the caller reports it with the task's key
                        result = _cause(exc)
                    yield key, result
                    item = next(todo, None)
                    if item is not None:
                        submit(item)
        finally:
            if started:
                ray.shutdown()
