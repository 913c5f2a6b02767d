"""The whole product: ``preflab serve`` with a real learner, labels through the HTTP API, a kill -9 of
the learner mid-run, a resume from its checkpoint, and a clean stop with no orphans."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sqlite3
import time

import pytest

from app.bench.serve import Client, ServeProcess, add_annotator, no_gold, wait_for
from app.store.payload import decode_payload

pytestmark = pytest.mark.slow

SETS = [
    "seed_steps=50",
    "unsup_steps=100",
    "feedback_every=300",
    "queries_per_session=2",
    "budget=6",
    "segment_length=10",
    "sac.hidden_dim=32",
    "sac.batch_size=32",
    "reward_hidden_dim=32",
    "reward_updates=20",
    "reward_update_epochs=0",
    "checkpoint_every=100",
    "eval_pairs=32",
    "threads=1",
    "poll_every=10",
    "steps=1000000",
    # Exact label counts at each stage need the fixed schedule; asking early and fitting in a thread
    # (the human-run defaults) are covered by test_serve_pseudo_labels and the serve benchmark.
    "ask_early=false",
    "fit_in_background=false",
]


def sql(db, query, *args):
    con = sqlite3.connect(db, timeout=30)
    try:
        return con.execute(query, args).fetchall()
    finally:
        con.close()


def alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def label_available(ann: Client, acked: list[str], n: int) -> None:
    """Answer up to ``n`` pairs that are ready now."""
    for _ in range(n):
        r = ann.call("GET", "/api/pairs/next")
        if r.status_code != 200:
            return
        pid = r.json()["pair_id"]
        r = ann.call("POST", f"/api/pairs/{pid}/label", {"choice": "left" if len(acked) % 3 else "right"})
        assert r.status_code == 201, r.text
        acked.append(pid)


def test_serve_label_kill_resume(tmp_path):
    inst = tmp_path / "instance"
    db = str(inst / "preflab.sqlite")
    args = ["--env", "cartpole_swingup", "--method", "pebble", "--undo-seconds", "1"]
    for s in SETS:
        args += ["--set", s]
    srv = ServeProcess(inst, args).start()
    acked: list[str] = []
    try:
        assert srv.password, srv.lines
        researcher = Client(srv.url).login("researcher", srv.password)
        no_gold(researcher)  # this scripted annotator answers blindly: it would not pass qualification
        ann = Client(srv.url).login("ann", add_annotator(researcher, "ann"))
        (run,) = researcher.runs()
        run_id = run["run_id"]
        assert run["status"] == "running" and run["teacher"] == "human"

        # First session: two pairs are posted, rendered, labeled over HTTP and consumed by the learner.
        def first_session():
            label_available(ann, acked, 2)
            return len(acked) >= 2

        wait_for(first_session, what="the first session's pairs")
        used = wait_for(
            lambda: researcher.runs()[0]["labels_used"] >= 2 and researcher.runs()[0], what="labels used"
        )
        assert used["labels_used"] == 2
        metrics = researcher.call("GET", f"/api/runs/{run_id}/metrics").json()
        wait_for(
            lambda: any(
                m["reward_accuracy"] is not None
                for m in researcher.call("GET", f"/api/runs/{run_id}/metrics").json()
            ),
            what="accuracy",
        )
        assert isinstance(metrics, list)

        # The learner checkpoints after consuming them; then kill -9 it mid-run.
        ckpts = inst / "runs" / run_id / "checkpoints"

        def with_labels():
            found = sorted(ckpts.glob("ckpt-*"))
            return found and json.loads((found[-1] / "state.json").read_text())["labels_used"] >= 2 and found

        wait_for(with_labels, what="a checkpoint with the labels")
        ((pid, holder),) = sql(db, "SELECT pid, holder FROM learner_leases WHERE run_id = ?", run_id)
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: not alive(pid), 30, what="the learner to die")
        newest = sorted(ckpts.glob("ckpt-*"))[-1]
        state = json.loads((newest / "state.json").read_text())

        # The supervisor restarts it; it resumes from that checkpoint with the same label count.
        def resumed():
            rows = sql(
                db, "SELECT pid, resumed_step, resumed_labels FROM learner_leases WHERE run_id = ?", run_id
            )
            return rows and rows[0][0] != pid and rows[0][1] is not None and rows[0]

        _, step, labels = wait_for(resumed, what="the restarted learner")
        assert step == state["step_count"] == int(newest.name.split("-")[1])
        assert labels == state["labels_used"] >= 2

        # Label the rest of the budget; every acknowledged label is used, once.
        def budget_spent():
            label_available(ann, acked, 2)
            return researcher.runs()[0]["labels_used"] >= 6

        wait_for(budget_spent, 300, every=0.5, what="the whole budget to be used")
        time.sleep(3)
        final = researcher.runs()[0]
        assert final["labels_used"] == len(acked) == 6
        assert final["status"] == "running"
        rows = sql(db, "SELECT id, payload FROM pairs WHERE run_id = ?", run_id)
        content = {
            hashlib.sha256(
                json.dumps(
                    {k: v.tolist() for k, v in decode_payload(p).items() if "obs" in k or "actions" in k}
                ).encode()
            ).hexdigest()
            for _, p in rows
        }
        assert len(content) == len(rows) == 6  # no pair posted twice
        assert len(set(acked)) == 6
        children = srv.children()
        # the web process, the learner and the default render workers
        assert len(children) == 2 + min(2, os.cpu_count() or 1) and srv.web_pid() in children
    finally:
        code = srv.stop()
    assert code == 0, "\n".join(srv.lines[-30:])
    assert not any(alive(p) for p in children)
    assert sql(db, "SELECT count(*) FROM learner_leases") == [(0,)]

    # A second `preflab serve` on the same instance resumes the unfinished run from its checkpoint.
    again = ServeProcess(inst, args).start()
    try:
        assert again.password is None  # the researcher exists already
        wait_for(lambda: any("resumed" in x for x in again.lines), 30, what="the resumed run line")

        def resumed_again():
            rows = sql(db, "SELECT resumed_step, resumed_labels FROM learner_leases")
            return rows and rows[0][0] is not None and rows[0]

        step2, labels2 = wait_for(resumed_again, what="the learner of the second serve")
        assert step2 >= final["env_steps"] - 100 and labels2 == 6
    finally:
        assert again.stop() == 0
