"""`preflab campaign new` (CLI contract): a run without a learner whose pairs keep their states and scenes;
bad files give one line naming the line and write nothing; idempotent on pair_id; old labels kept in meta."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
from click.testing import CliRunner
from sqlalchemy import func, select
from sqlmodel import Session

from app.cli import cli
from app.store.engine import make_engine
from app.store.models import Label, Pair, Run
from app.store.payload import decode_payload


def invoke(*args: str):
    return CliRunner().invoke(cli, list(args))


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Three scripted button-press pairs of 10 steps (each episode its own goal, none of them seed 0's)."""
    path = tmp_path_factory.mktemp("made") / "button.jsonl.gz"
    r = invoke("pairs", "make", "--env", "button-press", "--source", "scripted", "--pairs", "3",
               "--segment-length", "10", "--seed", "4", "--out", str(path), "--no-progress")  # fmt: skip
    assert r.exit_code == 0, r.output
    return path


def objs_of(path) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def write(path, objs, raw: dict[int, str] | None = None):
    texts = [json.dumps(o) for o in objs]
    for n, text in (raw or {}).items():
        texts[n - 1] = text
    path.write_text("".join(t + "\n" for t in texts))
    return path


def counts(url: str) -> tuple[int, int, int]:
    engine = make_engine(url)
    try:
        with Session(engine) as s:
            return tuple(s.exec(select(func.count()).select_from(m)).scalar_one() for m in (Run, Pair, Label))
    finally:
        engine.dispose()


def new(url: str, path, *more: str):
    return invoke("campaign", "new", "--env", "button-press", "--pairs", str(path), "--db", url, "--no-progress",
                  *more)  # fmt: skip


def test_a_campaign_is_a_running_run_without_a_learner_whose_pairs_await_rendering(made, tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    r = new(url, made, "--k", "2", "--gold", "0", "--instruction", "Which arm gets to the button?")
    assert r.exit_code == 0, r.output
    run_id = r.stdout.strip().splitlines()[-1]  # alone on the last line, for scripts
    assert "added 3 pairs, 0 there already" in r.stdout
    engine = make_engine(url)
    with Session(engine) as s:
        run = s.get(Run, run_id)
        assert (run.campaign, run.status, run.method, run.teacher, run.gold_first) == (True, "running", "campaign",
                                                                                         "human", 0)  # fmt: skip
        assert run.instruction == "Which arm gets to the button?"
        pairs = list(s.exec(select(Pair).where(Pair.run_id == run_id).order_by(Pair.created_at)).scalars())
    engine.dispose()
    objs = objs_of(made)
    assert [p.id for p in pairs] == [o["pair_id"] for o in objs]  # served in the file's order
    for pair, obj in zip(pairs, objs):
        assert (pair.render_status, pair.labels_wanted, pair.labels_count) == ("pending", 2, 0)
        arrays = decode_payload(pair.payload)
        for side in ("left", "right"):
            assert np.array_equal(arrays[f"{side}_states"], np.array(obj[side]["states"]))  # exact float64
            assert np.array_equal(arrays[f"{side}_obs"], np.array(obj[side]["observations"], np.float32))
            assert pair.scene[side] == obj[side]["scene"]  # what the render worker draws them in
        assert pair.meta["source"] == "scripted:button-press-v3" and pair.meta["from_run"] == obj["run_id"]


def test_importing_again_adds_nothing_and_another_run_cannot_take_the_pairs(made, tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert new(url, made, "--run", "camp1").exit_code == 0
    again = new(url, made, "--run", "camp1")
    assert again.exit_code == 0, again.output
    assert "added 0 pairs, 3 there already" in again.stdout
    other = new(url, made)  # a second campaign of the same pairs: pair_id is the key
    assert other.exit_code == 1
    assert other.stderr.strip() == f"error: {made}: line 1: pair_id {objs_of(made)[0]['pair_id']} belongs to run camp1"
    assert counts(url) == (1, 3, 0)  # its run was not made either
    walker = invoke("campaign", "new", "--env", "walker_walk", "--pairs", str(made), "--db", url, "--no-progress",
                    "--run", "camp1")  # fmt: skip
    assert walker.exit_code == 1 and "line 1: env 'button-press', but the campaign is of 'walker_walk'" in walker.stderr


def _bad_state(objs):
    objs[1]["right"]["states"][3][1] = 1e20  # qpos[0] of step 3: beyond MuJoCo's limit
    return objs, {}


def _wrong_shape(objs):
    objs[1]["left"]["observations"][4] = objs[1]["left"]["observations"][4][:-1]
    return objs, {}


def _nan(objs):
    text = json.dumps(objs[1]).replace(json.dumps(objs[1]["left"]["actions"][2][1]), "NaN", 1)
    return objs, {2: text}


def _missing_side(objs):
    del objs[1]["right"]
    return objs, {}


def _no_scene(objs):
    del objs[1]["left"]["scene"]
    return objs, {}


@pytest.mark.parametrize("breaks, says", [
    (_bad_state, "right.states[3] does not load into the button-press simulator: qpos[0] = 1e+20 is beyond"),
    (_wrong_shape, "left.observations must be a rectangular list of numbers"),
    (_nan, "NaN at column"),
    (_missing_side, "the right side is missing"),
    (_no_scene, "left.scene is missing"),
])  # fmt: skip
def test_a_bad_line_is_one_line_naming_it_and_nothing_is_written(made, tmp_path, breaks, says):
    objs, raw = breaks(objs_of(made))
    path = write(tmp_path / "bad.jsonl", objs, raw)
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    r = new(url, path)
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: line 2: ") and says in lines[0], r.stderr
    assert not (tmp_path / "db.sqlite").exists()  # checked before the database is even opened
    assert new(url, made, "--run", "c").exit_code == 0  # a good file into that database, then the bad again
    assert new(url, path, "--run", "c").exit_code == 1
    assert counts(url) == (1, 3, 0)


def test_a_labeled_file_is_labeled_again_with_its_old_labels_in_meta(made, tmp_path):
    objs = objs_of(made)
    labeled = []
    for i, obj in enumerate(objs):  # an export's shape: one line per label, the pair repeated
        for who, choice in (("ann", "left"), ("bob", "right" if i else "left")):
            labeled.append({**obj, "label": choice, "source": "human", "annotator": who,
                            "created_at": "2026-12-12T10:00:00Z", "response_ms": 900 + i})  # fmt: skip
    path = write(tmp_path / "labeled.jsonl", labeled)
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    r = new(url, path, "--k", "1")
    assert r.exit_code == 0, r.output
    assert "added 3 pairs, 0 there already, 6 old labels kept in meta, from 6 lines" in r.stdout
    assert counts(url) == (1, 3, 0)  # no Label rows: the old answers are not this campaign's
    engine = make_engine(url)
    with Session(engine) as s:
        pair = s.get(Pair, objs[1]["pair_id"])
    engine.dispose()
    assert pair.labels_count == 0 and pair.render_status == "pending"
    assert pair.meta["old_labels"] == [
        {"label": "left", "source": "human", "annotator": "ann", "created_at": "2026-12-12T10:00:00Z",
         "response_ms": 901},
        {"label": "right", "source": "human", "annotator": "bob", "created_at": "2026-12-12T10:00:00Z",
         "response_ms": 901},
    ]  # fmt: skip
    other_actions = labeled[3]["left"]["actions"]  # pair 1's, on a line of pair 0
    differs = [dict(labeled[0]), {**labeled[1], "left": {**labeled[1]["left"], "actions": other_actions}}]
    r = new(url, write(tmp_path / "differs.jsonl", differs))
    assert r.exit_code == 1 and f"line 2: pair_id {objs[0]['pair_id']} differs from line 1" in r.stderr
