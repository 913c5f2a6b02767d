"""app/store/campaign_import.py: chunked commits leave annotators free to write, yet nobody outside sees a
campaign before all of its pairs are in; what a failed or dead import wrote goes away."""

from __future__ import annotations

import shutil
from datetime import timedelta

import pytest
from sqlalchemy import func, select, update
from sqlmodel import Session

from app.render.worker import WorkerConfig, next_claim
from app.store.campaign_import import import_campaign
from app.store.campaigns import CampaignConfig, CampaignError, check_file
from app.store.engine import make_engine, transact
from app.store.models import Annotator, Pair, Run
from app.store.runs import list_runs
from learner.pair_files import read_pair_file, write_pair_file
from learner.pair_make import MakeConfig, make_pairs


def walker_file(path, n: int, seed: int = 4, first: int | None = None):
    """A real walker_walk pairs file of ``n`` pairs of 6 steps (or its first ``first``)."""
    recs = list(make_pairs(MakeConfig(env="walker_walk", pairs=n, seed=seed, segment_length=6)))
    write_pair_file(path, recs[:first])
    return path


def cfg(**kw) -> CampaignConfig:
    return CampaignConfig(env="walker_walk", run_id="camp", k=1, gold_first=0, **kw)


def pairs_of(engine, run_id: str) -> int:
    with Session(engine) as s:
        return s.exec(select(func.count()).select_from(Pair).where(Pair.run_id == run_id)).scalar_one()


def test_annotators_write_during_a_chunked_import_and_see_the_campaign_only_once_it_ends(
    app, engine, client_as, send, clock, clip_files, tmp_path
):
    path = walker_file(tmp_path / "w.jsonl", 6)
    checked = check_file(path, "walker_walk")
    ann, res = client_as(name="ann"), client_as("researcher", name="res")
    media = app.config["PREFLAB"].media_dir
    for clip in clip_files:
        shutil.copy(clip, media / clip.name)
    other = make_engine(str(engine.url), busy_ms=100)  # another process's engine: it waits 0.1 s, no more
    seen: dict = {}

    def tick() -> None:
        seen["lines"] = seen.get("lines", 0) + 1
        if seen["lines"] != 4:
            return
        seen["written"] = pairs_of(engine, "camp")  # two chunks of 2 committed
        transact(other, lambda s: s.add(Annotator(name="writer")))  # the lock is free between chunks
        # A render worker renders the hidden campaign's first pair (marked ready here as it would).
        claimed = transact(other, next_claim, WorkerConfig(worker_id="w"), clock())
        transact(other, lambda s: s.exec(update(Pair).where(Pair.id == claimed).values(
            render_status="ready", left_clip=clip_files[0].name, right_clip=clip_files[1].name, fps=30)))
        seen["claimed"] = claimed
        seen["next"] = ann.get("/api/pairs/next").status_code
        seen["listed"] = [(r["run_id"], r["status"], r["importing"]) for r in res.get("/api/runs").get_json()]
        seen["start"] = send(res, "/api/runs/camp/start").status_code

    result = import_campaign(engine, checked, cfg(), clock(), tick=tick, chunk=2)
    other.dispose()
    assert (result.created, result.pairs_added, result.pairs_present) == (True, 6, 0)
    assert seen["written"] == 4 and seen["claimed"] == checked_first(checked)
    assert seen["next"] == 204  # a rendered pair of a campaign still importing is nobody's yet
    assert seen["listed"] == [("camp", "created", True)] and seen["start"] == 409
    with Session(engine) as s:
        run = s.get(Run, "camp")
        assert (run.status, run.importing_until) == ("running", None)
        assert s.exec(select(Annotator).where(Annotator.name == "writer")).first() is not None
    got = ann.get("/api/pairs/next")
    assert got.status_code == 200 and got.get_json()["pair_id"] == seen["claimed"]  # ready the moment it opened


def checked_first(checked) -> str:
    return min(checked.first, key=lambda pid: checked.first[pid][0])


def test_pairs_for_an_existing_campaign_join_it_in_one_step(app, engine, clock, tmp_path):
    import_campaign(engine, check_file(walker_file(tmp_path / "a.jsonl", 5, first=2), "walker_walk"), cfg(), clock())
    checked = check_file(walker_file(tmp_path / "b.jsonl", 5), "walker_walk")
    seen: dict = {}

    def tick() -> None:
        seen["lines"] = seen.get("lines", 0) + 1
        if seen["lines"] == 4:
            seen["camp"] = pairs_of(engine, "camp")
            with Session(engine) as s:
                seen["runs"] = [r.id for r in list_runs(s)]
            try:
                import_campaign(engine, checked, cfg(), clock())
            except CampaignError as exc:
                seen["second"] = str(exc)

    result = import_campaign(engine, checked, cfg(), clock(), tick=tick, chunk=1)
    assert (result.created, result.pairs_added, result.pairs_present, result.lines) == (False, 3, 2, 5)
    assert seen["camp"] == 2 and seen["runs"] == ["camp"]  # the new pairs wait in a staging run nobody lists
    assert "being imported by another" in seen["second"]
    with Session(engine) as s:
        assert [r.id for r in s.exec(select(Run)).scalars()] == ["camp"]  # the staging run is gone
        order = list(s.exec(select(Pair.id).where(Pair.run_id == "camp").order_by(Pair.created_at)).scalars())
    assert order == [rec.pair_id for rec in read_pair_file(tmp_path / "b.jsonl")]


def test_a_failure_in_a_later_chunk_removes_the_chunks_before_it(app, engine, clock, tmp_path):
    path = walker_file(tmp_path / "w.jsonl", 5)
    checked = check_file(path, "walker_walk")
    last = max(checked.first, key=lambda pid: checked.first[pid][0])
    with Session(engine) as s:
        s.add(Run(id="live", env="walker_walk", method="pebble"))
        s.commit()
        s.add(Pair(id=last, run_id="live", env="walker_walk", segment_length=6, payload=b""))
        s.commit()
    with pytest.raises(CampaignError, match=rf"line 5: pair_id {last} belongs to run live"):
        import_campaign(engine, checked, cfg(), clock(), chunk=2)  # chunks of lines 1-2 and 3-4 committed
    with Session(engine) as s:
        assert [r.id for r in s.exec(select(Run)).scalars()] == ["live"]
        assert s.exec(select(func.count()).select_from(Pair)).scalar_one() == 1


def test_an_import_whose_process_died_is_removed_by_the_next(app, engine, clock, tmp_path):
    path = walker_file(tmp_path / "w.jsonl", 3)
    checked = check_file(path, "walker_walk")
    died = clock() - timedelta(seconds=1)  # its lease ran out: no chunk came for 10 minutes
    with Session(engine) as s:
        s.add(Run(id="camp", env="walker_walk", method="campaign", campaign=True, importing_until=died))
        s.add(Run(id="import-x", env="walker_walk", method="campaign", campaign=True, importing_until=died,
                  import_into="camp"))  # fmt: skip
        s.commit()
        for n, pid in enumerate(checked.first):
            s.add(Pair(id=pid, run_id=("camp", "import-x")[n % 2], env="walker_walk", segment_length=6, payload=b""))
        s.commit()
    result = import_campaign(engine, checked, cfg(), clock())
    assert (result.created, result.pairs_added, result.pairs_present) == (True, 3, 0)
    with Session(engine) as s:
        assert [r.id for r in s.exec(select(Run)).scalars()] == ["camp"]
        assert all(len(p) > 0 for p in s.exec(select(Pair.payload)).scalars())  # the new rows, not the dead ones
