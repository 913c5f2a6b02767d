"""Pairs files: the writer -> reader round trip, and one exact line error per kind of bad input."""

import gzip
import json

import numpy as np
import pytest

from learner.bench.pairs_jsonl import read_pairs, write_pairs
from learner.envs import STATE_SPEC
from learner.pair_files import EnvTable, PairFileError, read_pair_file, write_pair_file
from learner.pair_make import MakeConfig, make_pairs
from tests.learner.synthetic import make_pairs as synthetic_pairs


@pytest.fixture(scope="module")
def envs():
    table = EnvTable()
    yield table
    table.close()


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Three tiny pairs per env family, in memory and as a .jsonl.gz file."""
    out = {}
    for env in ("walker_walk", "button-press"):
        recs = list(make_pairs(MakeConfig(env, "random", pairs=3, seed=1, segment_length=10)))
        path = tmp_path_factory.mktemp("pairs") / f"{env}.jsonl.gz"
        assert write_pair_file(path, recs) == 3
        out[env] = (recs, path)
    return out


def lines_of(path) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def write_lines(path, objs, raw: dict[int, str] | None = None):
    """Write ``objs`` as lines (1-based ``raw`` replaces a line's text verbatim)."""
    texts = [json.dumps(o) for o in objs]
    for n, text in (raw or {}).items():
        texts[n - 1] = text
    path.write_text("".join(t + "\n" for t in texts))
    return path


@pytest.mark.parametrize("env", ["walker_walk", "button-press"])
def test_round_trip_keeps_every_array_exactly(made, envs, env):
    recs, path = made[env]
    back = list(read_pair_file(path, require_states=True, envs=envs))
    assert [r.line for r in back] == [1, 2, 3] and [r.pair_id for r in back] == [r.pair_id for r in recs]
    for a, b in zip(recs, back):
        assert b.label is None and b.renderable and b.env == env and b.segment_length == 10
        for side in ("left", "right"):
            x, y = getattr(a, side), getattr(b, side)
            for key in ("observations", "actions", "true_rewards", "states"):
                np.testing.assert_array_equal(getattr(x, key), getattr(y, key))
            assert y.states.dtype == np.float64 and y.observations.dtype == np.float32
            assert y.scene == x.scene
        assert b.extra["meta"]["made_by"] == "preflab pairs make"
    first = lines_of(path)[0]
    assert first["state_spec"] == STATE_SPEC == 1551 and "label" not in first
    if env == "button-press":
        assert set(first["left"]["scene"]) == {"body_pos"} and set(first["left"]["scene"]["body_pos"]) == {"box"}
    else:
        assert "scene" not in first["left"]


def test_the_reader_is_lazy(made, envs, tmp_path):
    objs = lines_of(made["walker_walk"][1])
    bad = write_lines(tmp_path / "lazy.jsonl", objs, raw={3: "{oops"})
    it = read_pair_file(bad, envs=envs)
    assert next(it).line == 1 and next(it).line == 2  # yielded before line 3 was read
    with pytest.raises(PairFileError, match=r": line 3: not JSON"):
        next(it)


def _set(obj, path, value):
    *head, last = path
    for k in head:
        obj = obj[k]
    obj[last] = value


# (env, what to do to line 2, the exact error after "FILE: line 2: ")
BAD = [
    ("walker_walk", lambda o: _set(o, ["left", "states", 4, 1], 1e20),
     "left.states[4] does not load into the walker_walk simulator: qpos[0] = 1e+20 is beyond MuJoCo's limit 1e+10"),
    ("walker_walk", lambda o: _set(o, ["right", "states", 0, 12], 1e11),
     "right.states[0] does not load into the walker_walk simulator: qvel[2] = 1e+11 is beyond MuJoCo's limit 1e+10"),
    ("walker_walk", lambda o: [row.pop() for row in o["right"]["observations"]],
     "right.observations has shape [10, 23], expected [10, 24]"),
    ("walker_walk", lambda o: o["left"]["states"].pop(),
     "left.states has shape [9, 19], expected [10, 19]"),
    ("button-press", lambda o: [row.append(0.0) for row in o["left"]["actions"]],
     "left.actions has shape [10, 5], expected [10, 4]"),
    ("walker_walk", lambda o: o.pop("right"), "the right side is missing"),
    ("walker_walk", lambda o: o["right"].pop("states"), "left carries states but right does not"),
    ("button-press", lambda o: o["left"].pop("scene"),
     "left.scene is missing: redrawing a Meta-World state needs its object and goal positions"),
    ("button-press", lambda o: _set(o, ["right", "scene"], {"body_pos": {"door": [0, 0.8, 0.1]}}),
     "right.scene.body_pos must name exactly ['box']"),
    ("button-press", lambda o: _set(o, ["right", "scene", "body_pos", "box"], [0, 80, 0.1]),
     "right.scene.body_pos.box lies beyond 10 m of the origin"),
    ("walker_walk", lambda o: o.update(label="maybe"),
     "label must be one of left, right, equal, skip, or absent"),
    ("walker_walk", lambda o: o.update(state_spec=14), "state_spec 14 is not the one this version reads (1551)"),
    ("walker_walk", lambda o: o.update(env="walker_run"), "unknown env 'walker_run'"),
]


@pytest.mark.parametrize("env,edit,why", BAD, ids=[b[2][:40] for b in BAD])
def test_a_bad_line_is_one_error_naming_its_line(made, envs, tmp_path, env, edit, why):
    objs = lines_of(made[env][1])
    edit(objs[1])
    bad = write_lines(tmp_path / "bad.jsonl", objs)
    with pytest.raises(PairFileError) as err:
        list(read_pair_file(bad, envs=envs))
    assert err.value.line == 2 and str(err.value).startswith(f"{bad}: line 2: {why}")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("text,why", [
    ('{"schema": "preflab.pair/1", "pair_id": "x"', "not JSON (Expecting ',' delimiter at column 44)"),
    ("[1, 2]", "must be a JSON object"),
    ("NaN", "NaN at column {col} is not a finite number"),
    ("-Infinity", "-Infinity at column {col} is not a finite number"),
])  # fmt: skip
def test_bad_json_and_non_finite_numbers(made, envs, tmp_path, text, why):
    objs = lines_of(made["walker_walk"][1])
    if text in ("NaN", "-Infinity"):  # a number in right.observations spelled as NaN / -Infinity
        good = json.dumps(objs[2])
        text = good.replace(json.dumps(objs[2]["right"]["observations"][3][5]), text, 1)
        assert text != good
        why = why.format(col=text.find(why.split()[0]) + 1)
    bad = write_lines(tmp_path / "bad.jsonl", objs, raw={3: text})
    with pytest.raises(PairFileError) as err:
        list(read_pair_file(bad, envs=envs))
    assert str(err.value) == f"{bad}: line 3: {why}"


def test_blank_lines_count_and_a_cut_gzip_is_a_line_error(made, envs, tmp_path):
    objs = lines_of(made["walker_walk"][1])
    spaced = tmp_path / "spaced.jsonl"
    spaced.write_text(json.dumps(objs[0]) + "\n\n" + json.dumps({**objs[1], "right": None}) + "\n")
    with pytest.raises(PairFileError, match=r"spaced.jsonl: line 3: right must be an object$"):
        list(read_pair_file(spaced, envs=envs))
    cut = tmp_path / "cut.jsonl.gz"
    cut.write_bytes(made["walker_walk"][1].read_bytes()[:-200])
    with pytest.raises(PairFileError, match=r"cut.jsonl.gz: line \d: the gzip stream is corrupt or cut short"):
        list(read_pair_file(cut, envs=envs))


def test_require_states_refuses_a_file_without_them(made, envs, tmp_path):
    objs = lines_of(made["walker_walk"][1])
    for o in objs:
        o["left"].pop("states"), o["right"].pop("states")
    plain = write_lines(tmp_path / "plain.jsonl", objs)
    assert len(list(read_pair_file(plain, envs=envs))) == 3
    with pytest.raises(PairFileError, match=r"line 1: left.states and right.states are missing"):
        list(read_pair_file(plain, require_states=True, envs=envs))


def test_an_old_export_line_still_parses(envs, tmp_path):
    # A line exactly as `preflab export` writes it (app/store/datasets.py): sorted keys, a label, no states.
    rng = np.random.default_rng(0)

    def side():
        return {"actions": rng.uniform(-1, 1, (5, 6)).tolist(), "observations": rng.normal(size=(5, 24)).tolist(),
                "true_rewards": rng.uniform(size=5).tolist()}

    line = {"annotator": "ann", "created_at": "2026-12-12T10:00:00Z", "env": "walker_walk", "label": "right",
            "left": side(), "pair_id": "run1-p0001", "response_ms": 1200, "right": side(), "run_id": "run1",
            "schema": "preflab.pair/1", "segment_length": 5, "source": "human", "swapped": False, "tags": []}
    f = tmp_path / "export.jsonl"
    f.write_text(json.dumps(line, sort_keys=True, separators=(",", ":")) + "\n")
    (rec,) = read_pair_file(f, envs=envs)
    assert rec.label == "right" and not rec.renderable and rec.extra["annotator"] == "ann"
    np.testing.assert_array_equal(rec.left.actions, np.float32(line["left"]["actions"]))


def test_a_benchmark_pool_file_still_parses(envs, tmp_path):
    # learner/bench/pairs_jsonl.py writes oracle-labeled pools; the pairs reader reads them, and the pool
    # reader reads what the pairs writer writes back.
    pairs = synthetic_pairs(4, h=6, obs_dim=24, act_dim=6)
    f = tmp_path / "pool.jsonl.gz"
    write_pairs(f, pairs, env="walker_walk")
    back = list(read_pair_file(f, envs=envs))
    returns = zip(pairs.left.true_rewards.sum(1), pairs.right.true_rewards.sum(1))
    want = ["left" if a >= b else "right" for a, b in returns]
    assert [r.label for r in back] == want
    again = tmp_path / "again.jsonl"
    write_pair_file(again, back)
    pool, _, env = read_pairs(again)
    assert env == "walker_walk" and len(pool) == 4
    np.testing.assert_array_equal(pool.left.obs, pairs.left.obs)


def test_same_seed_same_bytes_other_seed_other_pairs(made, tmp_path):
    recs, path = made["walker_walk"]
    again = tmp_path / "again.jsonl.gz"
    write_pair_file(again, make_pairs(MakeConfig("walker_walk", "random", pairs=3, seed=1, segment_length=10)))
    assert again.read_bytes() == path.read_bytes()
    other = list(make_pairs(MakeConfig("walker_walk", "random", pairs=3, seed=2, segment_length=10)))
    assert not np.array_equal(other[0].left.actions, recs[0].left.actions)
    assert {r.pair_id for r in other}.isdisjoint(r.pair_id for r in recs)
