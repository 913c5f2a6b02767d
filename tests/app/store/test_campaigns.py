"""app/store/campaigns.py: a campaign's pairs go through the ordinary render worker and labeling queue (k labels
from different annotators, side draws, exclusion, instructions), and a failed import writes nothing."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select
from sqlmodel import Session

from app.render.worker import WorkerConfig, run_worker
from app.store.campaign_import import import_campaign
from app.store.campaigns import CampaignConfig, CampaignError, check_file
from app.store.models import Label, Pair, Run
from app.store.users import set_excluded
from learner.pair_files import write_pair_file
from learner.pair_make import MakeConfig, make_pairs


def pairs_file(path, env: str = "button-press", n: int = 3, seed: int = 4):
    """A real pairs file: ``n`` pairs of 6 steps (button-press: scripted, each episode its own goal)."""
    source = "scripted" if env == "button-press" else "random"
    write_pair_file(path, make_pairs(MakeConfig(env=env, source=source, pairs=n, seed=seed, segment_length=6)))
    return path


@pytest.mark.slow
def test_campaign_pairs_are_rendered_and_labeled_k_times_through_the_queue(
    app, engine, client_as, send, clock, tmp_path
):
    path = pairs_file(tmp_path / "p.jsonl")
    cfg = CampaignConfig(env="button-press", k=2, run_id="camp", gold_first=0, instruction="Press the button.")
    result = import_campaign(engine, check_file(path, "button-press"), cfg, clock())
    assert (result.run_id, result.created, result.pairs_added) == ("camp", True, 3)
    media = app.config["PREFLAB"].media_dir
    assert run_worker(str(engine.url), media, WorkerConfig(poll_s=0.05, worker_id="w", render_ahead=3),
                      max_pairs=3) == 3  # fmt: skip
    with Session(engine) as s:
        pairs = list(s.exec(select(Pair).where(Pair.run_id == "camp")).scalars())
    assert {p.render_status for p in pairs} == {"ready"}
    assert all((media / p.left_clip).stat().st_size > 0 and p.left_clip.startswith("button-press-") for p in pairs)
    ann, bob, eve = client_as(name="ann"), client_as(name="bob"), client_as(name="eve")
    with Session(engine) as s:
        set_excluded(s, "eve", True)
        s.commit()
    assert eve.get("/api/pairs/next").status_code == 204  # an excluded account gets nothing
    for c in (ann, bob):
        got = []
        while (r := c.get("/api/pairs/next")).status_code == 200:
            body = r.get_json()
            got.append(body["pair_id"])
            assert body["instruction"] == "Press the button." and body["env"] == "button-press"
            with c.get(body["left_url"]) as clip:  # the rendered clip, under this annotator's own name
                assert clip.status_code == 200 and clip.data[4:8] == b"ftyp"
            assert send(c, f"/api/pairs/{body['pair_id']}/label", {"choice": "left"}).status_code == 201
        assert sorted(got) == sorted(p.id for p in pairs)  # each annotator answers each pair once
    cat = client_as(name="cat")
    assert cat.get("/api/pairs/next").status_code == 204  # k = 2 labels each: the campaign is done
    with Session(engine) as s:
        counts = s.exec(select(Pair.labels_count).where(Pair.run_id == "camp")).scalars().all()
        labels = list(s.exec(select(Label).join(Pair, Pair.id == Label.pair_id).where(Pair.run_id == "camp")).scalars())
    assert counts == [2, 2, 2] and len(labels) == 6
    assert all(lab.swapped is not None and lab.source == "human" for lab in labels)  # sides drawn per annotator


def test_a_pair_of_another_run_refuses_the_whole_import(app, engine, clock, tmp_path):
    path = pairs_file(tmp_path / "w.jsonl", env="walker_walk", n=4)
    checked = check_file(path, "walker_walk")
    ids = list(checked.first)
    with Session(engine) as s:
        s.add(Run(id="live", env="walker_walk", method="pebble"))
        s.commit()
        s.add(Pair(id=ids[3], run_id="live", env="walker_walk", segment_length=6, payload=b""))
        s.commit()
    with pytest.raises(CampaignError, match=rf"line 4: pair_id {ids[3]} belongs to run live"):
        import_campaign(engine, checked, CampaignConfig(env="walker_walk", run_id="c"), clock())
    with Session(engine) as s:
        assert s.get(Run, "c") is None  # the run it would have made is gone with the first three pairs
        assert s.exec(select(func.count()).select_from(Pair)).scalar_one() == 1


def test_check_file_refuses_a_file_changed_between_the_passes(app, engine, clock, tmp_path):
    path = pairs_file(tmp_path / "w.jsonl", env="walker_walk", n=2)
    checked = check_file(path, "walker_walk")
    pairs_file(path, env="walker_walk", n=2, seed=5)  # rewritten after the check (other pairs)
    with pytest.raises(CampaignError, match="changed while it was imported"):
        import_campaign(engine, checked, CampaignConfig(env="walker_walk", run_id="c"), clock())
    with Session(engine) as s:
        assert s.exec(select(func.count()).select_from(Pair)).scalar_one() == 0
        assert s.get(Run, "c") is None
