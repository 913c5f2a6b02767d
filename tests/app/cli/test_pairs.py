"""`preflab pairs make|check` (CLI contract): real envs, one-line errors naming the line, nothing written."""

from __future__ import annotations

import gzip
import json

import pytest
from click.testing import CliRunner
from sqlmodel import Session, select

from app.cli import cli
from app.cli.data import export_cmd
from app.store.engine import make_engine
from app.store.models import Label, Pair


def invoke(*args: str):
    return CliRunner().invoke(cli, list(args))


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Three pairs of 10 steps per env, made through the CLI (walker_walk random, button-press scripted)."""
    out = {}
    for env, source in (("walker_walk", "random"), ("button-press", "scripted")):
        path = tmp_path_factory.mktemp("made") / f"{env}.jsonl.gz"
        r = invoke("pairs", "make", "--env", env, "--source", source, "--pairs", "3", "--segment-length", "10",
                   "--seed", "4", "--out", str(path))  # fmt: skip
        assert r.exit_code == 0, r.output
        assert f"wrote 3 pairs of 10 steps ({env}, {source}) to {path}" in r.stdout
        assert "3/3" in r.stderr and "pair" in r.stderr  # the progress bar
        out[env] = path
    return out


def read_objs(path) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def write_objs(path, objs, raw: dict[int, str] | None = None):
    texts = [json.dumps(o) for o in objs]
    for n, text in (raw or {}).items():
        texts[n - 1] = text
    path.write_text("".join(t + "\n" for t in texts))
    return path


@pytest.mark.parametrize("env", ["walker_walk", "button-press"])
def test_made_files_check_clean(made, env):
    r = invoke("pairs", "check", str(made[env]))
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == f"{made[env]}: 3 valid pairs (0 labeled) of {env}"


def _nan(objs):
    return {2: json.dumps(objs[1]).replace(json.dumps(objs[1]["left"]["actions"][2][1]), "NaN", 1)}


# what to do to line 2 of the walker file; the message after "FILE: line 2: "
CASES = {
    "bad state": (lambda o: o[1]["right"]["states"][3].__setitem__(2, 1e20), {},
                  "right.states[3] does not load into the walker_walk simulator: qpos[1] = 1e+20"),
    "wrong shape": (lambda o: o[1]["left"]["actions"].pop(), {}, "left.actions has shape [9, 6], expected [10, 6]"),
    "NaN": (lambda o: None, _nan, "NaN at column"),
    "missing side": (lambda o: o[1].pop("left"), {}, "the left side is missing"),
    "bad JSON": (lambda o: None, lambda o: {2: json.dumps(o[1])[:-2]}, "not JSON (Expecting"),
}


@pytest.mark.parametrize("case", CASES)
def test_check_names_the_bad_line_and_writes_nothing(made, tmp_path, case):
    edit, raw, why = CASES[case]
    objs = read_objs(made["walker_walk"])
    edit(objs)
    bad = write_objs(tmp_path / "bad.jsonl", objs, raw(objs) if callable(raw) else raw)
    before = bad.read_bytes()
    r = invoke("pairs", "check", str(bad))
    assert r.exit_code == 1 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith(f"error: {bad}: line 2: {why}")
    assert bad.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["bad.jsonl"]


def _labeled(objs):
    for o in objs:
        o.update(label="left", source="oracle", annotator="oracle", created_at="2026-12-12T10:00:00Z")
    return objs


def test_import_takes_a_labeled_pairs_file_and_refuses_a_bad_one_whole(made, tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    good = write_objs(tmp_path / "good.jsonl", _labeled(read_objs(made["button-press"])))
    r = invoke("import", str(good), "--db", url)
    assert r.exit_code == 0 and "added 3 pairs and 3 labels from 3 lines" in r.stdout, r.output
    objs = _labeled(read_objs(made["walker_walk"]))
    for row in objs[2]["right"]["states"]:
        row.append(0.0)
    bad = write_objs(tmp_path / "bad.jsonl", objs)
    r = invoke("import", str(bad), "--db", url)
    assert r.exit_code == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "line 3: right.states has shape [10, 20], expected [10, 19]" in r.stderr
    engine = make_engine(url)
    with Session(engine) as s:  # the walker file added nothing: only button-press' 3 pairs are there
        assert {p.env for p in s.exec(select(Pair)).all()} == {"button-press"}
        assert len(s.exec(select(Label)).all()) == 3
    engine.dispose()


def test_a_failed_make_leaves_no_file(tmp_path):
    out = tmp_path / "never.jsonl.gz"
    for args, why in ((["--env", "walker_walk", "--source", "scripted"], "no scripted policy for walker_walk"),
                      (["--env", "cartpole_swingup", "--source", "run:r1", "--db",
                        f"sqlite:///{tmp_path / 'none.sqlite'}"], "no database at"),  # not made either
                      (["--env", "button-press", "--segment-length", "600"], "segment_length must be in 1..500")):
        r = invoke("pairs", "make", *args, "--pairs", "2", "--out", str(out))
        assert r.exit_code == 1 and why in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.output
        assert list(tmp_path.iterdir()) == []
    r = invoke("pairs", "make", "--env", "walker_walk", "--pairs", "0", "--out", str(out))
    assert r.exit_code == 2 and "0 is not in the range 1<=x<=1000000" in r.output


def test_an_old_export_checks_without_states_only(app, add_pairs, client_as, send, engine, tmp_path):
    c = client_as(name="ann")
    for pid in add_pairs(2):
        c.get("/api/pairs/next")
        send(c, f"/api/pairs/{pid}/label", {"choice": "right"})
    out = tmp_path / "export.jsonl"
    assert CliRunner().invoke(export_cmd, ["--db", str(engine.url), "--out", str(out)]).exit_code == 0
    r = invoke("pairs", "check", "--no-states", str(out))
    assert r.exit_code == 0 and r.stdout.strip() == f"{out}: 2 valid pairs (2 labeled) of walker_walk", r.output
    r = invoke("pairs", "check", str(out))
    assert r.exit_code == 1 and "line 1: left.states and right.states are missing" in r.stderr


def test_help_everywhere():
    for args in (["pairs", "--help"], ["pairs", "make", "--help"], ["pairs", "check", "--help"]):
        r = invoke(*args)
        assert r.exit_code == 0 and "Usage" in r.output
