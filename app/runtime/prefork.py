"""The web part of ``preflab serve`` under gunicorn's ``gthread`` worker, in a process of its own.

``preflab serve`` starts ``python -m app.runtime.prefork ...`` (``start_web``): gunicorn's master there,
``--workers`` forked web processes under it, each with ``--threads`` threads. One process is the
default, not only for ``--workers`` > 1: gunicorn's threaded worker waits on ``selectors`` (only the
sockets that are ready), where waitress walks every open connection on each wake-up; one gunicorn
process labels ~1.5x what 8 waitress threads do on SQLite (186 against 125 labels/s, docs/benchmarks.md).

The master runs in a child of ``serve``, never in ``serve`` itself: gunicorn reaps *every* child of its
process on SIGCHLD, and would take the supervisor's learners' exit codes (a kill -9'd learner would look
like one that finished and never be restarted). Each worker builds its own app (``preload_app`` off), so
no database connection crosses a fork; what the workers share (sessions, CSRF, login limits, the side
draw) lives in the database or the instance folder (``app.store.shared``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from app.config import Settings


def start_web(settings: Settings, host: str, port: int, workers: int, threads: int, role: str) -> subprocess.Popen:
    """Start the web process (stdout / stderr shared with this one: it prints the URL when listening),
    tied to this process's life (``PR_SET_PDEATHSIG``) and out of the terminal's Ctrl-C (``serve``
    stops it with SIGTERM: gunicorn's graceful stop)."""
    from app.runtime.supervisor import ROOT, die_with_parent

    args = ["--db", settings.database_url, "--instance", str(settings.instance_path), "--media",
            str(settings.media_dir), "--undo-seconds", str(settings.undo_seconds), "--host", host, "--port",
            str(port), "--workers", str(workers), "--threads", str(threads), "--role", role, "--owner",
            str(os.getpid())]  # fmt: skip
    return subprocess.Popen(
        [sys.executable, "-m", "app.runtime.prefork", *args],
        stdin=subprocess.DEVNULL,
        cwd=str(ROOT),
        preexec_fn=die_with_parent if sys.platform.startswith("linux") else None,
    )


def run_gunicorn(factory: Callable[[], object], host: str, port: int, workers: int, threads: int,
                 on_ready: Callable[[str], None], trusted: tuple[str, ...] = ()) -> None:  # fmt: skip
    """Serve ``factory()`` apps with ``workers`` processes until SIGTERM / SIGINT; ``on_ready(url)`` once
    listening (the port is the real one when ``port`` is 0)."""
    from gunicorn.app.base import BaseApplication

    class App(BaseApplication):
        def load_config(self):
            for key, value in {
                "bind": f"{host}:{port}",
                "workers": workers,
                "threads": threads,
                "worker_class": "gthread",
                "preload_app": False,
                "graceful_timeout": 30,
                "accesslog": None,
                "loglevel": "warning",  # its boot lines would bury the URL and the one-time password
                # The app decides whose X-Forwarded-* to believe (app.web.proxy); gunicorn must not first.
                "forwarded_allow_ips": ",".join(trusted),
                "when_ready": lambda server: on_ready(_url(server)),
            }.items():
                self.cfg.set(key, value)

        def load(self):
            return factory()

    App().run()


def _url(server) -> str:
    host, port = server.LISTENERS[0].sock.getsockname()[:2]
    return f"http://{host}:{port}/"


def main(argv: list[str] | None = None) -> None:
    """The web process: ``start_web``'s arguments; the settings' other fields come from the environment,
    as ``serve`` read them."""
    from app import create_app

    ap = argparse.ArgumentParser(prog="python -m app.runtime.prefork")
    for name in ("--db", "--instance", "--media", "--host", "--role"):
        ap.add_argument(name, required=True)
    for name in ("--undo-seconds", "--port", "--workers", "--threads", "--owner"):
        ap.add_argument(name, type=int, required=True)
    a = ap.parse_args(argv)
    settings = Settings.from_env(database_url=a.db, instance_path=Path(a.instance), media_dir=Path(a.media),
                                 undo_seconds=a.undo_seconds).resolved()  # fmt: skip

    def ready(url: str) -> None:
        # The pid is serve's: the one to stop. Flushed: serve's reader waits for this line.
        print(f"PrefLab serving on {url}  (pid {a.owner}; role {a.role}; {a.workers} web process"
              f"{'es' if a.workers > 1 else ''}; Ctrl-C to stop)", flush=True)  # fmt: skip

    run_gunicorn(lambda: create_app(settings), a.host, a.port, a.workers, a.threads, ready, settings.trusted_proxies)


if __name__ == "__main__":
    main()
