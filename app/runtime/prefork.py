"""``preflab serve --workers N``: the web app under gunicorn's pre-fork server (waitress stays the
embedded default for one process).

Each worker process builds its own app (``preload_app`` off), so no database connection crosses a
fork; what the workers must share (sessions, CSRF, login limits, the first researcher, the side draw)
already lives in the database or, on one host, the instance folder (``app.store.shared``).
"""

from __future__ import annotations

from collections.abc import Callable


def run_gunicorn(factory: Callable[[], object], host: str, port: int, workers: int, threads: int,
                 on_ready: Callable[[str], None]) -> None:  # fmt: skip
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
                "when_ready": lambda server: on_ready(_url(server)),
            }.items():
                self.cfg.set(key, value)

        def load(self):
            return factory()

    App().run()


def _url(server) -> str:
    host, port = server.LISTENERS[0].sock.getsockname()[:2]
    return f"http://{host}:{port}/"
