"""Issue 13 end to end: one PostgreSQL, two web processes, a render process and a learner process, each
with its own instance folder (own media folder, own secret file), sharing nothing but the database URL.
Labels go in through web A, every clip comes out through web B, every acknowledged label is a row."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select
from sqlmodel import Session

from app.bench.serve import Client, ServeProcess, wait_for
from app.store.engine import make_engine
from app.store.models import Label
from tests.app.store.test_postgres import pg_server, pg_url  # noqa: F401 - the fixtures

pytestmark = pytest.mark.slow

SETS = ["seed_steps=50", "unsup_steps=100", "feedback_every=300", "queries_per_session=3", "budget=6",
        "segment_length=10", "sac.hidden_dim=32", "sac.batch_size=32", "reward_hidden_dim=32",
        "reward_updates=20", "reward_update_epochs=0", "eval_pairs=32", "threads=1", "poll_every=10",
        "steps=1000000"]  # fmt: skip


def test_roles_on_separate_instances_share_only_the_database(pg_url, tmp_path):  # noqa: F811
    procs: list[ServeProcess] = []

    def start(name: str, *args: str) -> ServeProcess:
        p = ServeProcess(tmp_path / name, ["--db", pg_url, *args]).start()
        procs.append(p)
        return p

    try:
        web_a = start("web-a", "--role", "web")
        web_b = start("web-b", "--role", "web")
        assert web_a.password and web_b.password is None  # one first researcher between them
        researcher = Client(web_a.url).login("researcher", web_a.password)
        r = researcher.call("POST", "/api/runs", {"env": "cartpole_swingup", "method": "pebble", "teacher": "human",
                                                 "budget": 6, "config": {"preset": "cpu", "set": SETS}})  # fmt: skip
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        assert researcher.call("PUT", f"/api/runs/{run_id}/labeling", {"gold_first": 0, "gold_rate": 0}).ok
        assert researcher.call("POST", f"/api/runs/{run_id}/start").ok
        password = researcher.call("POST", "/api/users", {"name": "ann", "role": "annotator"}).json()["password"]
        start("render", "--role", "render", "--render-workers", "1")
        start("learner", "--role", "learner")
        ann_a = Client(web_a.url).login("ann", password)
        ann_b = Client(web_b.url).login("ann", password)  # the same account, through the other host
        acked: list[str] = []

        def label_some():
            resp = ann_a.call("GET", "/api/pairs/next")
            if resp.status_code == 200:
                pair = resp.json()
                for key in ("left_url", "right_url", "left_webm_url", "right_webm_url"):
                    if pair.get(key):  # rendered on the render host, stored in the database
                        clip = ann_b.http.get(web_b.url + pair[key], timeout=30)
                        assert clip.status_code == 200 and len(clip.content) > 1000, (key, clip.status_code)
                done = ann_a.call("POST", f"/api/pairs/{pair['pair_id']}/label", {"choice": "left"})
                assert done.status_code == 201, done.text
                acked.append(pair["pair_id"])
            return len(acked) >= 6

        wait_for(label_some, 300, every=0.5, what="six labels through web A")
        engine = make_engine(pg_url)
        with Session(engine) as s:
            rows = s.exec(select(func.count()).select_from(Label).where(Label.source == "human")).scalar_one()
        engine.dispose()
        assert rows == len(acked) == 6 and len(set(acked)) == 6
        used = wait_for(lambda: (run := researcher.runs()[0])["labels_used"] >= 6 and run, 240,
                        what="the learner host to use them")  # fmt: skip
        assert used["labels_used"] == 6
        assert not any((tmp_path / "web-b" / "media").glob("*.tmp"))  # clips land whole
    finally:
        for p in reversed(procs):
            assert p.stop() == 0, "\n".join(p.lines[-20:])
