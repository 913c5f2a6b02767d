"""Benchmark of a human-mode session: ``python -m app.bench.serve --out DIR``.

It starts the real ``preflab serve`` (web server, render worker, learner), logs in a scripted
annotator over HTTP that answers one pair every ``interval_s`` seconds for ``seconds``, and measures

- how long the client waited for a pair: from asking (``GET /api/pairs/next``) until a 200, polling
  again every 0.2 s while the answer is 204 (nothing rendered yet) — max, p95, median;
- the learner's env steps/s while serving (from ``/api/runs``), versus a headless ``Learner`` with the
  same config and an immediate oracle over the same number of steps, in the same invocation.

Writes ``DIR/serve.json``. The helpers (``ServeProcess``, ``Client``) also drive the e2e test.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TINY_SETS = (
    "seed_steps=500",
    "unsup_steps=1000",
    "feedback_every=1000",
    "queries_per_session=10",
    "budget=100",
    "segment_length=50",
    "threads=1",
    "steps=1000000",
)


@dataclass
class ServeProcess:
    """A ``preflab serve`` subprocess; ``url`` and ``password`` are parsed from its output."""

    instance: Path
    args: list[str] = field(default_factory=list)
    url: str = ""
    ready: bool = False  # a role without a web server has started
    password: str | None = None
    lines: list[str] = field(default_factory=list)

    def start(self, timeout: float = 120.0) -> ServeProcess:
        env = {
            **os.environ,
            "PREFLAB_INSTANCE": str(self.instance),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.runtime.serve", "--port", "0", *self.args],
            cwd=str(ROOT),
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        end = time.monotonic() + timeout
        while not (self.url or self.ready):  # a web role prints its URL, the others a "role" line
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError("preflab serve did not start:\n" + "\n".join(self.lines))
            time.sleep(0.1)
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if m := re.search(r"one-time password: (\S+)", line):
                self.password = m.group(1)
            if m := re.search(r"serving on (http://\S+?)/?\s", line):
                self.url = m.group(1)
            if line.startswith("PrefLab role "):
                self.ready = True

    def children(self, of: int | None = None) -> list[int]:
        """Pids of this process's live children (the web process, learners, render workers), or ``of``'s."""
        of, out = of or self.proc.pid, []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                if int(stat[1]) == of and stat[0] != "Z":
                    out.append(int(d.name))
        return out

    def web_pid(self) -> int | None:
        """The gunicorn web process's pid (``app.runtime.prefork``), if serve runs one."""
        for pid in self.children():
            try:
                if b"app.runtime.prefork" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    return pid
            except OSError:
                continue
        return None

    def stop(self, timeout: float = 120.0) -> int:
        """SIGTERM, wait; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=10)
        self.proc.stdout.close()
        return code


class Client:
    """A scripted browser: session cookie, CSRF header, JSON calls."""

    def __init__(self, url: str):
        import requests

        self.url, self.http = url, requests.Session()
        self.csrf = ""

    def login(self, name: str, password: str) -> Client:
        page = self.http.get(self.url + "/login").text
        token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
        r = self.http.post(
            self.url + "/login",
            data={"username": name, "password": password, "csrf_token": token},
            allow_redirects=False,
        )
        if r.status_code != 302:
            raise RuntimeError(f"login of {name} failed: {r.status_code}")
        landing = self.http.get(self.url + "/")
        self.password = password
        if landing.url.endswith("/account/password"):  # a printed one-time password: choose one first
            self.password = f"{password}-own"
            token = re.search(r'name="csrf_token" value="([^"]+)"', landing.text).group(1)
            done = self.http.post(self.url + "/account/password", data={
                "current": password, "new": self.password, "confirm": self.password, "csrf_token": token})  # fmt: skip
            if done.status_code != 200:
                raise RuntimeError(f"password change of {name} failed: {done.status_code}")
            landing = self.http.get(self.url + "/")
        self.csrf = re.search(r'name="csrf-token" content="([^"]+)"', landing.text).group(1)
        return self

    def call(self, method: str, path: str, body=None):
        return self.http.request(
            method, self.url + path, json=body, headers={"X-CSRFToken": self.csrf}, timeout=30
        )

    def runs(self) -> list[dict]:
        return self.call("GET", "/api/runs").json()

    def wait_for_pair(
        self, timeout: float = 600.0, poll_s: float = 0.2, reasons: list[str] | None = None
    ) -> tuple[dict | None, float]:
        """Ask for the next pair until a 200; returns (pair, seconds waited). With ``reasons``, appends
        the page's explanation (``/api/queue/why``) the first time a wait finds the queue empty."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            r = self.call("GET", "/api/pairs/next")
            if r.status_code == 200:
                return r.json(), time.monotonic() - t0
            if reasons is not None and time.monotonic() - t0 < poll_s:
                reasons.append(self.call("GET", "/api/queue/why").json()["reason"])
            time.sleep(poll_s)
        return None, time.monotonic() - t0


def wait_for(pred, timeout: float = 180.0, every: float = 0.3, what: str = "condition"):
    """Poll ``pred()`` until it returns something truthy and return that; AssertionError after ``timeout``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def no_gold(researcher: Client) -> None:
    """Turn gold pairs off on every run: a scripted annotator answering blindly would not qualify."""
    for run in researcher.runs():
        r = researcher.call("PUT", f"/api/runs/{run['run_id']}/labeling",
                            {"gold_first": 0, "gold_pass": 0, "gold_rate": 0})  # fmt: skip
        r.raise_for_status()


def add_annotator(researcher: Client, name: str) -> str:
    r = researcher.call("POST", "/api/users", {"name": name, "role": "annotator"})
    r.raise_for_status()
    return r.json()["password"]


def headless_rate(env: str, method: str, sets: list[str], steps: int) -> float:
    """Env steps/s of a headless Learner (immediate oracle) over ``steps`` steps of the same config."""
    import torch

    from learner.config import apply_overrides, preset
    from learner.loop import Learner

    torch.set_num_threads(1)
    cfg = apply_overrides(preset("cpu", env), [f"env={env}", f"method={method}", *sets])
    learner = Learner(cfg)
    t0 = time.perf_counter()
    learner.run(steps=steps)
    return steps / (time.perf_counter() - t0)


def simulate(
    out: Path,
    env: str = "cartpole_swingup",
    method: str = "strapper",
    seconds: float = 180.0,
    interval_s: float = 2.0,
    sets: tuple[str, ...] = TINY_SETS,
    ask_early: bool = True,
) -> dict:
    """Run the benchmark; returns (and writes to ``out/serve.json``) the numbers. ``ask_early=False``
    is the learner before issue 12: the next session only at a ``feedback_every`` point, fits in the
    loop's thread (``fit_in_background`` off too)."""
    out.mkdir(parents=True, exist_ok=True)
    flag = str(ask_early).lower()
    sets = (*sets, f"ask_early={flag}", f"fit_in_background={flag}")
    inst = out / "instance"
    args = ["--env", env, "--method", method, "--teacher", "human", "--undo-seconds", "2"]
    for s in sets:
        args += ["--set", s]
    srv = ServeProcess(inst, args).start()
    waits: list[float] = []
    reasons: list[str] = []
    samples: list[tuple[float, int]] = []
    labels = 0
    try:
        researcher = Client(srv.url).login("researcher", srv.password)
        no_gold(researcher)  # this measures the learner's schedule, not a scripted annotator's qualification
        ann = Client(srv.url).login("bench", add_annotator(researcher, "bench"))
        t_start = time.monotonic()
        first_pair_at = None
        while time.monotonic() - t_start < seconds:
            t_ask = time.monotonic()
            pair, waited = ann.wait_for_pair(timeout=max(1.0, seconds - (t_ask - t_start)), reasons=reasons)
            run = researcher.runs()[0]
            samples.append((time.monotonic(), run["env_steps"]))
            if pair is None:
                break
            if first_pair_at is None:
                first_pair_at = time.monotonic() - t_start  # the first session had to be reached first
            else:
                waits.append(waited)
            r = ann.call(
                "POST", f"/api/pairs/{pair['pair_id']}/label", {"choice": ("left", "right")[labels % 2]}
            )
            labels += r.status_code == 201
            time.sleep(max(0.0, interval_s - (time.monotonic() - t_ask)))
        final = researcher.runs()[0]
    finally:
        code = srv.stop()
    (t0, s0), (t1, s1) = samples[0], samples[-1]
    serving_steps = s1 - s0
    serving_rate = serving_steps / (t1 - t0) if t1 > t0 else float("nan")
    headless = headless_rate(env, method, list(sets), max(1000, s1))
    w = np.array(waits) if waits else np.zeros(1)
    result = {
        "env": env,
        "method": method,
        "seconds": seconds,
        "interval_s": interval_s,
        "sets": list(sets),
        "labels_posted": labels,
        "labels_used": final["labels_used"],
        "env_steps": final["env_steps"],
        "first_pair_after_s": first_pair_at,
        "wait_for_pair_s": {
            "max": float(w.max()),
            "p95": float(np.percentile(w, 95)),
            "median": float(np.median(w)),
            "n": len(waits),
        },
        "empty_queue_reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
        "steps_per_s_serving": serving_rate,
        "steps_per_s_headless": headless,
        "serve_exit_code": code,
        "cpus": os.cpu_count(),
    }
    (out / "serve.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--env", default="cartpole_swingup", show_default=True)
@click.option("--method", default="strapper", show_default=True)
@click.option("--seconds", default=180.0, show_default=True)
@click.option("--interval", default=2.0, show_default=True, help="Seconds per label.")
@click.option("--set", "sets", multiple=True, help="Learner config overrides (default: a small schedule).")
@click.option("--ask-early/--no-ask-early", default=True, show_default=True,
              help="The learner posts its next session when the queue runs dry and fits in a thread "
                   "(off: the old schedule).")
def main(out: Path, env: str, method: str, seconds: float, interval: float, sets: tuple[str, ...],
         ask_early: bool) -> None:
    """Simulate a human-mode session and compare the learner's speed with a headless run."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks: stop the server
    result = simulate(out, env, method, seconds, interval, sets or TINY_SETS, ask_early)
    click.echo(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
