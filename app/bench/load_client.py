"""Simulated annotators for the label API benchmark: each logs in, then loops next pair → label.

``drive`` spreads them over several client processes (threads within each), so that at 200
annotators the client's own GIL is not what the latencies measure. By default every request opens and
closes its own TCP connection (urllib); ``keep_alive`` gives each annotator one persistent connection, as a
browser tab keeps one. Everyone logs in first; the
timed part starts together for all of them.
"""

from __future__ import annotations

import http.client
import http.cookiejar
import io
import json
import multiprocessing as mp
import os
import re
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable


def login(base: str, name: str, password: str, keep_alive: bool = False):
    """A cookie-keeping opener logged in as ``name`` (``keep_alive``: on one persistent connection,
    ``KeepAlive``; else urllib's, a connection per request), and the page's CSRF token for the API."""
    jar = http.cookiejar.CookieJar()
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(jar))
    page = opener.open(base + "/login").read().decode()
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    form = f"username={name}&password={password}&csrf_token={token}".encode()
    opener.open(urllib.request.Request(base + "/login", data=form))
    page = opener.open(base + "/").read().decode()
    token = re.search(r'name="csrf-token" content="([^"]+)"', page).group(1)
    return (KeepAlive(base, jar) if keep_alive else opener), token


class _Body(io.BytesIO):
    """A read response: its status and its whole body (a persistent connection must be drained)."""

    def __init__(self, status: int, body: bytes):
        super().__init__(body)
        self.status = status


class KeepAlive:
    """One persistent HTTP/1.1 connection with the login's cookies, as a browser tab holds: the same ``open``
    as the urllib opener for the calls ``annotate`` makes, without a TCP connect and close per request."""

    def __init__(self, base: str, jar: http.cookiejar.CookieJar):
        parts = urllib.parse.urlsplit(base)
        self.host, self.port = parts.hostname, parts.port
        self.cookies = {c.name: c.value for c in jar}
        self.conn: http.client.HTTPConnection | None = None

    def open(self, req: str | urllib.request.Request) -> _Body:
        """Send ``req`` (a URL, or a Request with method, body and headers); the response read whole."""
        if isinstance(req, str):
            req = urllib.request.Request(req)
        url = urllib.parse.urlsplit(req.full_url)
        path = url.path + (f"?{url.query}" if url.query else "")
        headers = {**dict(req.header_items()), "Cookie": "; ".join(f"{k}={v}" for k, v in self.cookies.items())}
        for attempt in range(2):  # the server may close an idle connection: one reconnect
            if self.conn is None:
                self.conn = http.client.HTTPConnection(self.host, self.port, timeout=600)
            try:
                self.conn.request(req.get_method(), path, body=req.data, headers=headers)
                resp = self.conn.getresponse()
                body = resp.read()
                break
            except (http.client.HTTPException, ConnectionError):
                self.conn.close()
                self.conn = None
                if attempt:
                    raise
        for cookie in resp.headers.get_all("Set-Cookie") or []:
            name, _, value = cookie.split(";", 1)[0].partition("=")
            self.cookies[name.strip()] = value.strip()
        if resp.getheader("Connection", "").lower() == "close":
            self.conn.close()
            self.conn = None
        return _Body(resp.status, body)


def annotate(base: str, opener, token: str, start: float, seconds: float, pace: float, offset: float,
             out: dict) -> None:  # fmt: skip
    """Label from ``start`` for ``seconds``: at once again (``pace`` 0) or one label per ``pace`` s."""
    due, until = start + offset, start + seconds
    time.sleep(max(0.0, start - time.time()))
    while time.time() < until:
        if pace:
            time.sleep(max(0.0, due - time.time()))
            due += pace
            if time.time() >= until:
                break
        t0 = time.perf_counter()
        resp = opener.open(base + "/api/pairs/next")
        out["next"].append(time.perf_counter() - t0)
        if resp.status == 204:  # as the page does: a wait the server names is waited out, else the queue is done
            why = json.load(opener.open(base + "/api/queue/why"))
            if why["reason"] != "checking":  # checking: qualification answers settle at the undo window's end
                break
            time.sleep(min(float(why["retry_after_s"]), max(0.0, until - time.time())))
            due = max(due, time.time())
            continue
        pid = json.load(resp)["pair_id"]
        req = urllib.request.Request(base + f"/api/pairs/{pid}/label", data=b'{"choice":"left"}', method="POST",
                                     headers={"Content-Type": "application/json", "X-CSRFToken": token})  # fmt: skip
        t0 = time.perf_counter()
        try:
            code = opener.open(req).status
        except urllib.error.HTTPError as exc:
            code = exc.code
        out["label"].append(time.perf_counter() - t0)
        out["codes"].append(code)


def run_group(base: str, people: list[tuple[str, str, float]], seconds: float, pace: float, barrier,
              results, keep_alive: bool = False) -> None:  # fmt: skip
    """One client process: log ``people`` (name, password, start offset) in, wait for every other
    process at ``barrier``, label, put the latencies and status codes on ``results``."""
    sessions = [login(base, name, password, keep_alive) for name, password, _ in people]
    barrier.wait()
    start = time.time() + 0.2
    out: dict[str, list] = {"next": [], "label": [], "codes": []}
    threads = [threading.Thread(target=annotate, args=(base, op, tok, start, seconds, pace, off, out))
               for (op, tok), (_, _, off) in zip(sessions, people)]  # fmt: skip
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    results.put(out)


def cpu_seconds(pids: set[int]) -> float:
    """User + system CPU seconds so far of ``pids`` (Linux ``/proc``; 0 for processes that are gone)."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def processes(name: str | None = None, parent: int | None = None) -> set[int]:
    """Pids whose command name is ``name`` and / or that descend from ``parent`` (itself included)."""
    import glob

    stats = {}
    for path in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(path) as f:
                raw = f.read()
        except OSError:
            continue
        comm, rest = raw[raw.index("(") + 1 : raw.rindex(")")], raw.rsplit(")", 1)[1].split()
        stats[int(path.split("/")[2])] = (comm, int(rest[1]))
    if parent is None:
        return {p for p, (c, _) in stats.items() if c == name}
    tree, grew = {parent}, True
    while grew:
        more = {p for p, (_, pp) in stats.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return {p for p in tree if name is None or stats.get(p, ("",))[0] == name}


def drive(base: str, passwords: dict[str, str], seconds: float, pace: float = 0.0, procs: int = 1,
          watch: dict[str, Callable[[], set[int]]] | None = None, keep_alive: bool = False) -> dict:  # fmt: skip
    """Every annotator against ``base`` for ``seconds``, in ``procs`` client processes; their merged
    latencies (s) and label status codes. Paced starts are spread evenly over the first ``pace`` s.
    ``watch``: named pid lookups (run when the timed part starts: web workers and database backends
    exist by then) whose CPU seconds over it go into ``cpu_s``, with the clients'."""
    people = [(n, p, pace * i / len(passwords)) for i, (n, p) in enumerate(passwords.items())]
    procs = max(1, min(procs, len(people)))
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(procs + 1), ctx.Queue()
    workers = [ctx.Process(target=run_group, args=(base, people[i::procs], seconds, pace, barrier, results,
                                                   keep_alive))
               for i in range(procs)]  # fmt: skip
    for w in workers:
        w.start()
    barrier.wait(timeout=600)  # everyone is logged in: the timed part starts
    clients = {w.pid for w in workers}
    groups = {**{k: find() - clients for k, find in (watch or {}).items()}, "clients": clients}
    cpu0 = {k: cpu_seconds(v) for k, v in groups.items()}
    merged: dict = {"next": [], "label": [], "codes": []}
    parts = [results.get(timeout=seconds + 600) for _ in workers]
    # Processes born during the timed part (database backends for connections the pools open under
    # load) count whole.
    ended = {**{k: find() - clients for k, find in (watch or {}).items()}, "clients": clients}
    merged["cpu_s"] = {k: round(cpu_seconds(v | ended[k]) - cpu0[k], 1) for k, v in groups.items()}
    for part in parts:
        for k in ("next", "label", "codes"):
            merged[k] += part[k]
    for w in workers:
        w.join()
    return merged
