"""RELIABILITY 33 through the real CLI: two ``preflab serve --role web`` processes with instance folders of
their own and no ``SECRET_KEY`` are one deployment (issue 25, item 2)."""

from __future__ import annotations

import multiprocessing as mp
import shutil
from datetime import datetime, timezone

import pytest

from app.bench.serve import Client, ServeProcess
from app.store.engine import make_engine
from tests.app.conftest import insert_pairs, make_clip

pytestmark = pytest.mark.slow


def _clip_bytes(client: Client, base: str, url: str) -> bytes:
    r = client.http.get(base + url, timeout=30)
    assert r.status_code == 200, (url, r.status_code)
    return r.content


def test_33_two_web_hosts_share_one_secret_cookies_and_side_draws(tmp_path, monkeypatch):
    monkeypatch.delenv("SECRET_KEY", raising=False)
    db_url = f"sqlite:///{tmp_path / 'deployment.sqlite'}"
    hosts: list[ServeProcess] = []
    try:
        for name in ("host-a", "host-b"):
            hosts.append(ServeProcess(tmp_path / name, ["--db", db_url, "--role", "web"]).start())
        a, b = hosts
        assert not (tmp_path / "host-a" / "secret_key").exists() and not (tmp_path / "host-b" / "secret_key").exists()
        researcher = Client(a.url).login("researcher", a.password or b.password)
        # A cookie from host A is a login on host B.
        researcher.url = b.url
        assert researcher.call("GET", "/api/runs").status_code == 200
        password = researcher.call("POST", "/api/users", {"name": "ann", "role": "annotator"}).json()["password"]
        # Pairs (clips made here, one folder per host: SQLite means files, as on one machine).
        clips = tmp_path / "clips"
        clips.mkdir()
        for i, name in enumerate(("a.mp4", "b.mp4")):
            make_clip(clips / name, shift=10 * i)
        for host in ("host-a", "host-b"):
            for name in ("a.mp4", "b.mp4"):
                shutil.copy(clips / name, tmp_path / host / "media" / name)
        engine = make_engine(db_url)
        insert_pairs(engine, 12, datetime.now(timezone.utc), run_id="run1")
        engine.dispose()
        ann = Client(a.url).login("ann", password)
        for _ in range(12):  # the same (annotator, pair) is shown with the same sides by both hosts
            ann.url = a.url
            pair = ann.call("GET", "/api/pairs/next").json()
            ann.url = b.url
            again = ann.call("GET", "/api/pairs/next").json()  # my reservation, through the other host
            assert again["pair_id"] == pair["pair_id"] and again["left_url"] == pair["left_url"]
            assert _clip_bytes(ann, a.url, pair["left_url"]) == _clip_bytes(ann, b.url, pair["left_url"])
            assert ann.call("POST", f"/api/pairs/{pair['pair_id']}/label", {"choice": "left"}).status_code == 201
    finally:
        for p in hosts:
            p.stop()


def _secret_of(instance: str, url: str, out) -> None:
    from app import create_app

    app = create_app({"instance_path": instance, "database_url": url})
    out.put(app.config["SECRET_KEY"])
    app.extensions["preflab.engine"].dispose()


def test_33_processes_starting_at_once_on_a_fresh_folder_agree_on_a_key(tmp_path, monkeypatch):
    monkeypatch.delenv("SECRET_KEY", raising=False)
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    instance = str(tmp_path / "fresh")
    procs = [ctx.Process(target=_secret_of, args=(instance, f"sqlite:///{tmp_path / 'fresh.sqlite'}", out))
             for _ in range(6)]  # fmt: skip
    for p in procs:
        p.start()
    keys = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert all(p.exitcode == 0 for p in procs)
    assert len(set(keys)) == 1 and len(keys[0]) >= 32  # never "", never two keys
