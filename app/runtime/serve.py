"""``preflab serve``: the whole product in one process tree — web server, render worker(s), learner.

With no arguments: walker_walk, strapper, a human teacher, SQLite in the instance folder, the ``cpu``
preset. It migrates the database, creates the first researcher (printing its one-time password) when
there is none, creates the run (or reuses the newest unfinished one for the same env and method),
starts the web server (gunicorn's threaded worker in a child process, ``app.runtime.prefork``; waitress in
this process where gunicorn is missing or with ``--server waitress``) and the supervisor, prints the URL,
and on Ctrl-C / SIGTERM stops everything: learners checkpoint and exit, render workers finish their clip.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import threading
import time
from pathlib import Path

import click
from sqlalchemy import select
from sqlmodel import Session

from app.config import Settings, utcnow
from app.store.engine import transact
from app.store.models import Annotator, Run

FIRST_RESEARCHER = "researcher"
ROLES = ("all", "web", "render", "learner")
SERVERS = ("gunicorn", "waitress") if importlib.util.find_spec("gunicorn") else ("waitress",)
UNFINISHED = ("created", "running", "stopped")


def ensure_researcher(s: Session) -> str | None:
    """Create the first researcher if there is none; returns its new password (else None). Several
    processes starting at once on an empty database make one: the losers of the race on the unique name
    (a concurrent insert, or one committed since the check) get None."""
    from sqlalchemy.exc import IntegrityError

    from app.store.users import create_user

    if s.exec(select(Annotator.id).where(Annotator.role == "researcher")).first() is not None:
        return None
    try:
        with s.begin_nested():  # a savepoint: the failed insert leaves the transaction usable
            # Printed once, so it sits in whatever captured stdout: changed at first login (RELIABILITY 35).
            return create_user(s, FIRST_RESEARCHER, "researcher", one_time=True, admin=True)
    except (IntegrityError, ValueError):
        return None


def ensure_run(
    s: Session, env: str, method: str, teacher: str, budget: int, config: dict
) -> tuple[Run, bool]:
    """The newest unfinished run of ``env`` / ``method`` (set running), or a new running one."""
    from app.store.runs import create_run

    run = (
        s.exec(
            select(Run)
            .where(Run.env == env, Run.method == method, Run.status.in_(UNFINISHED))
            .order_by(Run.created_at.desc())
            .limit(1)
        )
        .scalars()
        .first()
    )
    reused = run is not None
    if run is None:
        run = create_run(s, env, method, teacher, budget, config, utcnow())
    run.status, run.error, run.updated_at = "running", None, utcnow()
    s.add(run)
    s.flush()
    return run, reused


def build_config(env: str, method: str, overrides: tuple[str, ...]):
    """Validate the learner config early (unknown env / field -> a one-line error)."""
    from learner.config import apply_overrides, preset
    from learner.loop import METHODS

    if method not in METHODS:
        raise click.BadParameter(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    try:
        return apply_overrides(preset("cpu", env), [f"env={env}", f"method={method}", *overrides])
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


@click.command("serve")
@click.option("--env", default="walker_walk", show_default=True, help="Environment of a new run.")
@click.option("--method", default="strapper", show_default=True, help="Reward-learning method.")
@click.option(
    "--teacher", type=click.Choice(["human", "oracle", "mixed"]), default="human", show_default=True
)
@click.option(
    "--db", "db_url", help="SQLAlchemy URL (default: $DATABASE_URL, else the instance's SQLite file)."
)
@click.option("--media", "media_dir", type=click.Path(file_okay=False), help="Folder for rendered clips.")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=5000, show_default=True, type=int, help="0 picks a free port.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Learner config field.")
@click.option("--threads", default=8, show_default=True, help="Web server threads per web process.")
@click.option(
    "--render-workers",
    default=min(2, os.cpu_count() or 1),
    show_default="2 (1 on one core)",
    help="Render worker processes; one renders a Meta-World pair in ~2.1 s here, just slower than 2 s a label.",
)
@click.option("--render-ahead", default=4, show_default=True, type=click.IntRange(1, 100_000),
              help="Ready pairs to keep beyond those annotators hold: about the annotators labeling at once.")
@click.option("--undo-seconds", default=20, show_default=True, help="Undo window; labels are used after it.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 64),
              help="Web processes (gunicorn's pre-fork server).")
@click.option("--server", "server_name", type=click.Choice(SERVERS), default=SERVERS[0], show_default=True,
              help="Web server: gunicorn's threaded worker in its own process (not on Windows), or waitress "
                   "in this one (one process; ~1.5x the CPU per label on SQLite, docs/benchmarks.md).")
@click.option(
    "--role", type=click.Choice(ROLES), default="all", show_default=True,
    help="all: everything here; web: the web server only; render: render workers only; learner: learners "
         "only. Roles share nothing but --db (clips: see docs).",
)  # fmt: skip
def serve_command(
    env, method, teacher, db_url, media_dir, host, port, overrides, threads, render_workers, render_ahead, undo_seconds,
    workers, server_name, role,
) -> None:
    """Run PrefLab: web server, render worker(s) and the learner, until Ctrl-C / SIGTERM (``--role``: a part)."""
    from waitress import create_server

    from app import create_app
    from app.runtime.supervisor import Supervisor

    cfg = build_config(env, method, overrides)
    settings = Settings.from_env(
        database_url=db_url, media_dir=Path(media_dir) if media_dir else None, undo_seconds=undo_seconds
    ).resolved()
    app = create_app(settings)  # migrates the database
    engine = app.extensions["preflab.engine"]
    password = transact(engine, ensure_researcher) if role in ("all", "web") else None
    if role == "all":  # split roles: researchers create runs on the dashboard
        config = {"preset": "cpu", "set": list(overrides)}
        run, reused = transact(engine, ensure_run, env, method, teacher, cfg.loop.budget, config)
        if reused and json.loads(run.config_json or "{}") != config:
            click.echo(f"note: run {run.id} keeps the config it was created with: {run.config_json}")
    if password:
        click.echo(f"first researcher: {FIRST_RESEARCHER}  one-time password: {password}")
    if role == "all":
        click.echo(f"run {run.id} ({run.env}, {run.method}, teacher {run.teacher}){' resumed' if reused else ''}")
    if workers > 1 and server_name != "gunicorn":
        raise click.UsageError("--workers > 1 needs --server gunicorn")
    server = web = sup = None
    if role in ("all", "web") and server_name == "gunicorn":
        engine.dispose()  # the web process has its own; this one keeps the supervisor's checks only
    elif role in ("all", "web"):
        # With trusted proxies the app itself decides whose X-Forwarded-For to believe (app.web.proxy).
        server = create_server(app, host=host, port=port, threads=threads,
                               clear_untrusted_proxy_headers=not settings.trusted_proxies)  # fmt: skip
        web = threading.Thread(target=server.run, name="waitress", daemon=True)
    if role != "web":
        sup = Supervisor(
            settings.database_url,
            settings.instance_path,
            settings.media_dir,
            render_workers=render_workers if role in ("all", "render") else 0,
            render_ahead=render_ahead,
            run_learners=role in ("all", "learner"),
            undo_seconds=undo_seconds,
            log=lambda m: click.echo(m, err=True),
        )
    done = [False]  # a flag, not an Event: Event.set inside a signal handler can deadlock (render worker)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.__setitem__(0, True))
    if sup is not None:
        sup.start()
    if web is not None:
        web.start()
    elif role in ("all", "web"):  # gunicorn: the web process prints the URL once it listens
        from app.runtime.prefork import start_web

        web = start_web(settings, host, port, workers, threads, role)
    if server is not None:
        url = f"http://{host}:{server.effective_port}/"
        click.echo(f"PrefLab serving on {url}  (pid {os.getpid()}; role {role}; Ctrl-C to stop)", color=False)
    elif web is None:
        click.echo(f"PrefLab role {role} on {engine.url.render_as_string(hide_password=True)} (pid {os.getpid()})")
    try:
        while not done[0]:
            time.sleep(0.2)
            if web is not None and not _alive(web):
                raise click.ClickException("the web server stopped")
    finally:
        click.echo("stopping: learners checkpoint, render workers finish their clip ...", err=True)
        if sup is not None:
            sup.stop()
        if server is not None:
            server.close()
        elif web is not None:
            _stop_web(web)
        engine.dispose()
        click.echo("stopped", err=True)


def _alive(web) -> bool:
    return web.is_alive() if isinstance(web, threading.Thread) else web.poll() is None


def _stop_web(proc, grace_s: float = 40.0) -> None:
    """SIGTERM the gunicorn web process (its workers finish their requests), SIGKILL after ``grace_s``."""
    import subprocess

    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


if __name__ == "__main__":
    serve_command()
