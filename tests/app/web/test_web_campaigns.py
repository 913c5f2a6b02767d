"""app/web/campaigns.py: the dashboard's campaign panel counts what annotators did (pairs, pace, ETA, agreement,
gold accuracy, position bias), and an uploaded pairs file makes a campaign or is refused with one line."""

from __future__ import annotations

import gzip
import json
import shutil

from sqlalchemy import func, select, update
from sqlmodel import Session

from app.store import queries
from app.store.campaign_import import import_campaign
from app.store.campaigns import CampaignConfig, check_file
from app.store.models import Pair, Run
from learner.pair_files import write_pair_file
from learner.pair_make import MakeConfig, make_pairs
from tests.app.conftest import account_id

SECRET = "test-secret"


def walker_file(path, n: int = 3):
    write_pair_file(path, make_pairs(MakeConfig(env="walker_walk", pairs=n, seed=4, segment_length=6)))
    return path


def answer(client, send, clock, app, learner_choice=None, press=None) -> tuple[str, bool]:
    """Take the next pair and answer it: in the learner's order, or by pressing a side as shown."""
    pid = client.get("/api/pairs/next").get_json()["pair_id"]
    swapped = queries.shown_swapped(SECRET, account_id(app, client.account.name), pid)
    shown = press or (queries.SWAP_CHOICE[learner_choice] if swapped else learner_choice)
    assert send(client, f"/api/pairs/{pid}/label", {"choice": shown}).status_code == 201
    clock.advance(60)
    return pid, swapped


def test_the_campaign_panel_counts_pairs_pace_agreement_gold_and_position_bias(
    app, engine, client_as, send, clock, clip_files, tmp_path
):
    checked = check_file(walker_file(tmp_path / "w.jsonl"), "walker_walk")
    import_campaign(engine, checked, CampaignConfig(env="walker_walk", k=2, run_id="camp", gold_first=1, gold_pass=0,
                                                    gold_rate=0.0), clock())  # fmt: skip
    media = app.config["PREFLAB"].media_dir
    for clip in clip_files:
        shutil.copy(clip, media / clip.name)
    with Session(engine) as s:
        s.exec(update(Pair).values(render_status="ready", left_clip=clip_files[0].name, right_clip=clip_files[1].name))
        s.commit()
    res = client_as("researcher", name="res")
    first = min(checked.first, key=lambda p: checked.first[p][0])
    assert send(res, "/api/runs/camp/gold", {"pair_id": first, "answer": "left"}).status_code == 201
    ann, bob = client_as(name="ann"), client_as(name="bob")
    started = clock()
    answer(ann, send, clock, app, "left")  # the gold pair, answered right
    clock.advance(30)  # past the undo window: qualified (pass with 0 right: everyone passes)
    ann_swaps = [answer(ann, send, clock, app, "left")[1] for _ in range(2)]  # not p1: its gold copy was hers
    _, bob_gold_swapped = answer(bob, send, clock, app, press="left")
    clock.advance(30)
    bob_swaps = [answer(bob, send, clock, app, press="left")[1] for _ in range(2)]  # presses the left clip as shown
    assert ann.get("/api/pairs/next").status_code == 204
    r = res.get("/api/runs/camp/campaign")
    assert r.status_code == 200
    p = r.get_json()
    assert (p["pairs"], p["labeled"], p["with_k"], p["left"], p["labels_left"], p["k"]) == (3, 2, 2, 1, 2, 2)
    assert p["labels_last_hour"] == 6 and p["ready"] == 1  # gold answers are answers too; p1 waits, rendered
    elapsed = (clock() - started).total_seconds()  # since the first label (the gold answer, at ``started``)
    assert p["labels_per_hour"] == round(6 * 3600 / elapsed, 1)
    assert p["eta_s"] == round(2 / p["labels_per_hour"] * 3600)
    agree = [not s for s in bob_swaps]  # bob's press means "left" in the learner's order unless swapped for him
    assert (p["pairs_with_2_votes"], p["unanimous"]) == (2, sum(agree))
    assert p["mean_agreement"] == sum(1.0 if a else 0.5 for a in agree) / 2
    assert p["pairwise_agreement"] == sum(agree) / 2
    people = {a["annotator"]: a for a in p["annotators"]}
    assert people.keys() == {"ann", "bob"}
    assert (people["ann"]["gold_right"], people["ann"]["gold_answered"], people["ann"]["labels"]) == (1, 1, 3)
    assert people["bob"]["gold_right"] == int(not bob_gold_swapped)
    assert people["ann"]["left_rate"] == sum(not s for s in ann_swaps) / 2  # pressed shown-left when unswapped
    assert people["bob"]["left_rate"] == 1.0
    assert res.get("/api/runs/nope/campaign").status_code == 404


def counts(engine) -> tuple[int, int]:
    with Session(engine) as s:
        return tuple(s.exec(select(func.count()).select_from(m)).scalar_one() for m in (Run, Pair))


def test_an_uploaded_pairs_file_makes_a_campaign_and_a_bad_one_is_refused_with_its_line(
    app, engine, client_as, tmp_path
):
    res, ann = client_as("researcher", name="res"), client_as(name="ann")
    path = walker_file(tmp_path / "w.jsonl", 2)
    lines = path.read_text().splitlines()
    obj = json.loads(lines[1])
    obj["left"]["observations"][3][2] = float("nan")
    bad = tmp_path / "bad.jsonl.gz"
    with gzip.open(bad, "wt") as f:
        f.write(lines[0] + "\n" + json.dumps(obj) + "\n")

    def post(client, file, **form):
        with open(file, "rb") as fh:
            return client.post("/api/campaigns", data={"file": (fh, file.name), **form},
                               headers={"X-CSRFToken": client.csrf}, content_type="multipart/form-data")  # fmt: skip

    r = post(res, bad, env="walker_walk", k="2")
    assert r.status_code == 400 and counts(engine) == (0, 0)
    error = r.get_json()["error"]
    assert error.startswith("bad.jsonl.gz: line 2: NaN at column ") and error.endswith("is not a finite number")
    assert post(res, path, env="walker_walk", k="0").status_code == 400 and counts(engine) == (0, 0)
    assert post(res, path, env="nope", k="2").status_code == 400
    assert post(ann, path, env="walker_walk", k="2").status_code == 403 and counts(engine) == (0, 0)
    r = post(res, path, env="walker_walk", k="2", gold="0", run_id="up")
    assert r.status_code == 201, r.get_json()
    assert r.get_json() == {"run_id": "up", "created": True, "pairs_added": 2, "pairs_present": 0, "lines": 2}
    with Session(engine) as s:
        run = s.get(Run, "up")
        assert (run.campaign, run.status, run.gold_first) == (True, "running", 0)
        assert set(s.exec(select(Pair.labels_wanted).where(Pair.run_id == "up")).scalars()) == {2}
