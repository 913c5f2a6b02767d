"""``preflab serve``'s default method (strapper) under a human teacher reports its pseudo-labels: how many
distinct unlabeled pairs it kept per feedback session and how many of them were right, and a sample of them
that serve's render worker renders for the research view while the annotator is never handed one."""

from __future__ import annotations

import pytest

from app.bench.serve import Client, ServeProcess, add_annotator, no_gold, wait_for

pytestmark = pytest.mark.slow

SETS = [
    "seed_steps=50", "unsup_steps=100", "feedback_every=300", "queries_per_session=3", "budget=6",
    "segment_length=10", "sac.hidden_dim=32", "sac.batch_size=32", "reward_hidden_dim=32", "reward_updates=30",
    "reward_update_epochs=0", "semi_threshold=0.6", "eval_pairs=32", "threads=1", "poll_every=10",
    "steps=1000000",
]  # fmt: skip


def test_strapper_under_a_person_reports_pseudo_labels_per_session(tmp_path):
    args = ["--env", "cartpole_swingup", "--undo-seconds", "1"]  # no --method: the default, strapper
    for s in SETS:
        args += ["--set", s]
    srv = ServeProcess(tmp_path / "instance", args).start()
    try:
        researcher = Client(srv.url).login("researcher", srv.password)
        no_gold(researcher)  # this scripted annotator answers blindly: it would not pass qualification
        ann = Client(srv.url).login("ann", add_annotator(researcher, "ann"))
        (run,) = researcher.runs()
        assert run["method"] == "strapper" and run["teacher"] == "human"

        def answered_one_session():
            r = ann.call("GET", "/api/pairs/next")
            if r.status_code == 200:
                pid = r.json()["pair_id"]
                assert ann.call("POST", f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
            rounds = researcher.call("GET", f"/api/runs/{run['run_id']}/pseudo").json()
            return rounds or None

        (rnd, *_) = wait_for(answered_one_session, 240, every=0.5, what="a pseudo-label round")
        # A session point that finds some answers in refits on those (a slow annotator, a slow machine): the
        # first round saw 1 to 3 labels, and drew 10 unlabeled pairs per label (the unlabeled ratio).
        assert 1 <= rnd["labels_used"] <= 3 and rnd["n_candidates"] == 10 * rnd["labels_used"]
        assert 0 <= rnd["n_passed"] <= rnd["n_candidates"]
        if rnd["n_passed"]:
            assert 0.0 <= rnd["accuracy"] <= 1.0  # against the simulator's reward, for the researcher only
        page = researcher.call("GET", "/research")
        assert page.status_code == 200 and 'id="pseudo-rounds"' in page.text
        if rnd["n_passed"]:  # the watched sample: up to 20 of the kept pairs, rendered, never offered to ann

            def rendered_sample():
                view = researcher.call("GET", f"/api/review/{run['run_id']}/pseudo").json()
                return view if view["fit"] and view["rendered"] == len(view["pairs"]) else None

            view = wait_for(rendered_sample, 180, every=1.0, what="the rendered pseudo-label sample")
            assert len(view["pairs"]) == min(20, view["kept"]) and all(r["left_url"] for r in view["pairs"])
            sample = {r["pair_id"] for r in view["pairs"]}
            served = ann.call("GET", "/api/pairs/next")
            assert served.status_code == 204 or served.json()["pair_id"] not in sample
    finally:
        assert srv.stop() == 0
