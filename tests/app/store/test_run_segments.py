"""app/store/run_segments.py through `preflab pairs make --source run:ID`: a real run's stored pairs (real env
rollouts, submitted by the HumanTeacher) become a pairs file whose states load and that a campaign imports."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
from click.testing import CliRunner
from sqlmodel import Session, select

from app.cli import cli
from app.runtime.human_teacher import HumanTeacher
from app.store.models import Pair, Run
from app.store.payload import decode_payload
from learner.envs import make_env
from learner.replay import ReplayBuffer

H = 20  # the run's segment length


def invoke(*args: str):
    return CliRunner().invoke(cli, list(args))


def real_run(engine, run_id: str, env_name: str, seed: int, n_pairs: int, states: bool = True) -> None:
    """A run whose learner stepped ``env_name`` (seeded as its loop would) and asked ``n_pairs`` queries."""
    with Session(engine) as s:
        s.add(Run(id=run_id, env=env_name, method="pebble", status="running", budget=50,
                  config_json=json.dumps({"seed": seed, "segment_length": H})))  # fmt: skip
        s.commit()
    env = make_env(env_name, seed=seed)
    buf = ReplayBuffer(400, env.obs_dim, env.act_dim, env.state_dim if states else 0)
    rng = np.random.default_rng(seed)
    obs = env.reset(seed=seed)
    for _ in range(300):
        state, action = env.physics_state(), rng.uniform(-1, 1, env.act_dim).astype(np.float32)
        step = env.step(action.astype(np.float64))
        buf.add(obs, action, 0.0, step.reward, step.obs, step.terminated, step.success, state, 0)
        obs = step.obs
    env.close()
    HumanTeacher(engine, run_id, env_name, H).submit(buf.sample_pairs(n_pairs, H, rng))


def read_objs(path) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def stored_side(engine, ref: dict) -> dict[str, np.ndarray]:
    with Session(engine) as s:
        arrays = decode_payload(s.get(Pair, ref["pair"]).payload)
    window = slice(ref["offset"], ref["offset"] + len(ref["_states"]))
    return {k: arrays[f"{ref['side']}_{k}"][window] for k in ("obs", "actions", "states")}


def test_a_runs_segments_load_into_the_simulator_and_round_trip_through_a_campaign(engine, tmp_path):
    real_run(engine, "live", "walker_walk", seed=2, n_pairs=4)
    url, out = str(engine.url), tmp_path / "cut.jsonl.gz"
    r = invoke("pairs", "make", "--env", "walker_walk", "--source", "run:live", "--pairs", "3", "--segment-length",
               "10", "--db", url, "--out", str(out))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert f"wrote 3 pairs of 10 steps (walker_walk, run:live) to {out}" in r.stdout
    assert "3/3" in r.stderr  # the progress bar
    objs = read_objs(out)
    env = make_env("walker_walk", seed=0)
    refs = set()
    for o in objs:
        assert o["segment_length"] == 10 and o["meta"]["source"] == "run:live" and "label" not in o
        for side in ("left", "right"):
            ref = o["meta"][side]
            refs.add((ref["pair"], ref["side"], ref["offset"]))
            assert all(env.check_state(np.asarray(st)) is None for st in o[side]["states"])
            back = stored_side(engine, {**ref, "_states": o[side]["states"]})  # the very steps the run stored
            assert np.array_equal(back["states"], np.asarray(o[side]["states"]))
            assert np.array_equal(back["obs"], np.asarray(o[side]["observations"], np.float32))
            assert np.array_equal(back["actions"], np.asarray(o[side]["actions"], np.float32))
    env.close()
    assert len(refs) == 6  # six distinct segments: no segment is paired with itself or used twice
    r = invoke("campaign", "new", "--env", "walker_walk", "--pairs", str(out), "--k", "2", "--gold", "0",
               "--run", "again", "--db", url, "--no-progress")  # fmt: skip
    assert r.exit_code == 0 and r.stdout.strip().splitlines()[-1] == "again", r.output
    with Session(engine) as s:
        rows = {p.id: p for p in s.exec(select(Pair).where(Pair.run_id == "again"))}
    assert sorted(rows) == sorted(o["pair_id"] for o in objs)
    for o in objs:
        arrays = decode_payload(rows[o["pair_id"]].payload)
        assert np.array_equal(arrays["right_states"], np.asarray(o["right"]["states"]))
        assert rows[o["pair_id"]].labels_wanted == 2
    again = tmp_path / "again.jsonl.gz"  # the same arguments, the same bytes
    r = invoke("pairs", "make", "--env", "walker_walk", "--source", "run:live", "--pairs", "3", "--segment-length",
               "10", "--db", url, "--out", str(again), "--no-progress")  # fmt: skip
    assert r.exit_code == 0 and again.read_bytes() == out.read_bytes(), r.output


def test_a_meta_world_runs_segments_carry_the_scene_of_its_seed(engine, tmp_path):
    real_run(engine, "press", "button-press", seed=3, n_pairs=2)
    out = tmp_path / "press.jsonl.gz"
    r = invoke("pairs", "make", "--env", "button-press", "--source", "run:press", "--pairs", "2", "--db",
               str(engine.url), "--out", str(out), "--no-progress")  # the run's own length, 20, by default
    assert r.exit_code == 0 and "wrote 2 pairs of 20 steps" in r.stdout, r.output
    seeded, other = make_env("button-press", seed=3), make_env("button-press", seed=0)
    want = seeded.scene()
    assert want != other.scene()  # else this test could not tell the run's scene from seed 0's
    for o in read_objs(out):
        for side in ("left", "right"):
            assert o[side]["scene"] == want
            seeded.load_scene(o[side]["scene"])
            assert all(seeded.check_state(np.asarray(st)) is None for st in o[side]["states"])
    seeded.close()
    other.close()
    r = invoke("pairs", "check", str(out))
    assert r.exit_code == 0 and "2 valid pairs (0 labeled) of button-press" in r.stdout, r.output


@pytest.mark.parametrize("case", ["unknown", "empty", "stateless", "other env", "too few", "too long"])
def test_a_run_with_nothing_to_cut_is_a_one_line_error_and_no_file(engine, tmp_path, case):
    if case in ("too few", "other env", "too long"):
        real_run(engine, "r", "cartpole_swingup", seed=0, n_pairs=2)
    elif case == "stateless":
        real_run(engine, "r", "cartpole_swingup", seed=0, n_pairs=2, states=False)
    elif case == "empty":
        with Session(engine) as s:
            s.add(Run(id="r", env="cartpole_swingup", method="pebble"))
            s.commit()
    env, n, length = "cheetah_run" if case == "other env" else "cartpole_swingup", 3 if case == "too few" else 1, \
        "40" if case == "too long" else "20"  # fmt: skip
    why = {"unknown": "no run 'r' in the database",
           "empty": "run r has no stored pairs to cut segments from",
           "stateless": "run r's 2 stored pairs carry no physics states: nothing to render",
           "other env": "run r is a cartpole_swingup run, not cheetah_run",
           "too few": "run r has 4 distinct segments of 20 steps: at most 2 pairs, not 3",
           "too long": "run r's segments have 20 steps: --segment-length must be at most 20"}[case]  # fmt: skip
    out = tmp_path / "out" / "never.jsonl.gz"
    out.parent.mkdir()
    r = invoke("pairs", "make", "--env", env, "--source", "run:r", "--pairs", str(n), "--segment-length", length,
               "--db", str(engine.url), "--out", str(out))  # fmt: skip
    assert r.exit_code == 1 and r.stderr == f"error: {why}\n", r.output
    assert list(out.parent.iterdir()) == []
