"""The JSONL export carries what rendering needs (states, scene) and a per-pair aggregate, and reads back:
export -> import -> export is equal, and export -> import as a campaign -> export gives the same pairs."""

from __future__ import annotations

import json
import shutil

import numpy as np
from sqlalchemy import select, update
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import datasets, db
from app.store.campaign_import import import_campaign
from app.store.campaigns import CampaignConfig, check_file
from app.store.engine import make_engine
from app.store.migrations import migrate
from app.store.models import Pair
from app.store.payload import decode_payload
from app.store.users import create_user
from learner.pair_files import read_pair_file, write_pair_file
from learner.pair_make import MakeConfig, make_pairs
from tests.app.conftest import Account, account_id, csrf_of, engine_of, login, shown_choice

SECRET = "test-secret"
#: learner-order answers per annotator on the two pairs (file order)
PLAN = {"ann": ("left", "left"), "bob": ("right", "left"), "cat": ("skip", "equal")}


def make_ready(app, clip_files) -> None:
    """The campaign's pairs as a render worker leaves them (the clips themselves are not under test here)."""
    media = app.config["PREFLAB"].media_dir
    for clip in clip_files:
        shutil.copy(clip, media / clip.name)
    with Session(engine_of(app)) as s:
        s.exec(update(Pair).values(render_status="ready", left_clip=clip_files[0].name,
                                   right_clip=clip_files[1].name, fps=30))  # fmt: skip
        s.commit()


def label(app, order: list[str], plan: dict[str, tuple[str, ...]]) -> None:
    """Each annotator of ``plan`` answers every pair through the API, in the learner's order as planned."""
    for name, choices in plan.items():
        account = Account(name, db.transact(engine_of(app), create_user, name, "annotator"), "annotator")
        c = app.test_client()
        assert login(c, account).status_code == 302
        uid = account_id(app, name)
        for _ in order:
            pid = c.get("/api/pairs/next").get_json()["pair_id"]
            pressed = shown_choice(SECRET, uid, pid, choices[order.index(pid)])
            r = c.post(f"/api/pairs/{pid}/label", json={"choice": pressed}, headers={"X-CSRFToken": csrf_of(c)})
            assert r.status_code == 201, r.get_json()


def labeled_campaign(app, clock, clip_files, tmp_path):
    """Two scripted button-press pairs (each its own scene), labeled by ann, bob and cat (k = 3)."""
    path = tmp_path / "button.jsonl"
    write_pair_file(path, make_pairs(MakeConfig(env="button-press", source="scripted", pairs=2, seed=4,
                                                segment_length=6)))  # fmt: skip
    cfg = CampaignConfig(env="button-press", k=3, run_id="camp", gold_first=0)
    import_campaign(engine_of(app), check_file(path, "button-press"), cfg, clock())
    make_ready(app, clip_files)
    recs = list(read_pair_file(path))
    label(app, [r.pair_id for r in recs], PLAN)
    return recs


def export(engine) -> list[str]:
    with Session(engine) as s:
        return list(datasets.export_lines(s))


def test_the_export_carries_states_scenes_and_the_aggregate_and_reimports_equal(app, clock, clip_files, tmp_path):
    recs = labeled_campaign(app, clock, clip_files, tmp_path)
    lines = export(engine_of(app))
    objs = [json.loads(line) for line in lines]
    assert len(objs) == 6
    by_pair = {r.pair_id: r for r in recs}
    for obj in objs:
        rec = by_pair[obj["pair_id"]]
        for name, side in (("left", rec.left), ("right", rec.right)):
            assert np.array_equal(np.array(obj[name]["states"]), side.states)  # float64, exactly
            assert obj[name]["scene"] == side.scene and side.scene["body_pos"]["box"]
    first, second = (next(o["aggregate"] for o in objs if o["pair_id"] == r.pair_id) for r in recs)
    assert first == {"votes": {"left": 1, "right": 1, "equal": 0, "skip": 1}, "majority": None, "agreement": 0.5}
    assert second == {"votes": {"left": 2, "right": 0, "equal": 1, "skip": 0}, "majority": "left",
                      "agreement": 0.6667}  # fmt: skip
    other = make_engine(f"sqlite:///{tmp_path / 'other.sqlite'}")
    migrate(other)
    assert datasets.import_jsonl(other, lines).labels_added == 6
    assert export(other) == lines  # states, scenes and aggregates included
    with Session(other) as s:
        pair = s.get(Pair, recs[0].pair_id)
        assert np.array_equal(decode_payload(pair.payload)["left_states"], recs[0].left.states)
        assert pair.scene == {"left": recs[0].left.scene, "right": recs[0].right.scene}
    other.dispose()


def test_an_export_imported_as_a_campaign_exports_the_same_pairs(app, clock, clip_files, tmp_path):
    recs = labeled_campaign(app, clock, clip_files, tmp_path)
    out = tmp_path / "export.jsonl"
    datasets.write_export(engine_of(app), out)
    before = {o["pair_id"]: o for o in map(json.loads, out.read_text().splitlines())}
    again = create_app(Settings(instance_path=tmp_path / "again", secret_key=SECRET, clock=clock))
    cfg = CampaignConfig(env="button-press", k=1, run_id="again", gold_first=0)
    result = import_campaign(engine_of(again), check_file(out, "button-press"), cfg, clock())
    assert (result.pairs_added, result.lines) == (2, 6)  # one pair per pair_id, its three labels kept in meta
    with Session(engine_of(again)) as s:
        metas = {p.id: p.meta for p in s.exec(select(Pair)).scalars()}
    assert all(len(m["old_labels"]) == 3 for m in metas.values())
    make_ready(again, clip_files)
    label(again, [r.pair_id for r in recs], {"dan": ("right", "equal")})
    after = {o["pair_id"]: o for o in map(json.loads, export(engine_of(again)))}
    assert after.keys() == before.keys()
    for pid, obj in after.items():
        for key in ("left", "right", "env", "segment_length", "tags"):
            assert obj[key] == before[pid][key], key  # observations, actions, rewards, states and scene
        assert obj["run_id"] == "again" and obj["meta"]["from_run"] == before[pid]["meta"]["from_run"]
    engine_of(again).dispose()
