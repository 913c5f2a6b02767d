"""How long a new user waits for the first pair (issue 29): ``python -m app.bench.first_pair --out DIR``.

It starts the real ``preflab serve`` with its defaults (walker_walk, the cpu preset, gold as shipped), logs
in the printed researcher and one annotator at once, and measures from the line that prints the URL to the
annotator's first 200 from ``GET /api/pairs/next`` (polled every 0.2 s), keeping what ``/api/queue/why``
told them meanwhile (the countdown a person reads). Then it stops that run, creates and starts a new one as
the dashboard's "Create and start" does, and measures again from the start request. Writes
``DIR/first_pair.json``; run it beside a CPU-bound job (``bench reward --jobs 2``) for the loaded number.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import click

from app.bench.serve import Client, ServeProcess, add_annotator


def _first_pair(ann: Client, t0: float, timeout: float) -> tuple[float | None, list[dict]]:
    """Seconds from ``t0`` (monotonic) to the annotator's first pair, and each new wait message seen."""
    said: list[dict] = []
    while time.monotonic() - t0 < timeout:
        if ann.call("GET", "/api/pairs/next").status_code == 200:
            return time.monotonic() - t0, said
        why = ann.call("GET", "/api/queue/why").json()
        if not said or said[-1]["message"] != why["message"]:
            said.append({"after_s": round(time.monotonic() - t0, 1), "reason": why["reason"],
                         "message": why["message"], "retry_after_s": why["retry_after_s"]})  # fmt: skip
        time.sleep(0.2)
    return None, said


def measure(out: Path, timeout: float = 600.0, new_run: bool = True) -> dict:
    """Run the measurement; returns (and writes) ``first_pair.json``."""
    out.mkdir(parents=True, exist_ok=True)
    if (out / "instance").exists():  # an existing database prints no password and has its runs already
        raise click.ClickException(f"{out / 'instance'} exists: the measure is of a fresh start; use a new --out")
    srv = ServeProcess(out / "instance", [])
    t_spawn = time.monotonic()
    srv.start(timeout=180)
    t_url = time.monotonic()  # the moment the URL is printed: what a person sees first
    result: dict = {"serve_args": "preflab serve (defaults)", "cpus": os.cpu_count(),
                    "serve_started_s": round(t_url - t_spawn, 1)}  # fmt: skip
    try:
        researcher = Client(srv.url).login("researcher", srv.password)
        ann = Client(srv.url).login("ann", add_annotator(researcher, "ann"))
        first, said = _first_pair(ann, t_url, timeout)
        run = researcher.runs()[0]
        result["first_run"] = {"run": {k: run.get(k) for k in ("env", "method", "status")},
                               "first_pair_after_url_s": None if first is None else round(first, 1),
                               "env_steps_then": run.get("env_steps"), "messages": said}  # fmt: skip
        if new_run:
            researcher.call("POST", f"/api/runs/{run['run_id']}/stop").raise_for_status()
            made = researcher.call("POST", "/api/runs", {"env": run["env"], "method": run["method"]})
            made.raise_for_status()
            new_id = made.json()["run_id"]
            t_start = time.monotonic()
            researcher.call("POST", f"/api/runs/{new_id}/start").raise_for_status()
            first, said = _first_pair(ann, t_start, timeout)
            result["new_run"] = {"first_pair_after_start_s": None if first is None else round(first, 1),
                                 "messages": said}  # fmt: skip
    finally:
        result["serve_exit_code"] = srv.stop()
    (out / "first_pair.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--timeout", default=600.0, show_default=True, help="Seconds to wait for each first pair.")
@click.option("--new-run/--no-new-run", default=True, show_default=True,
              help="Also stop the run, create and start another, and time its first pair.")
def main(out: Path, timeout: float, new_run: bool) -> None:
    """Time the first pair after ``preflab serve`` prints its URL (and after Start of a new run)."""
    click.echo(json.dumps(measure(out, timeout, new_run), indent=2))


if __name__ == "__main__":
    main()
