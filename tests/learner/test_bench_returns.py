"""The return study's journal: slices resume, a changed config is refused, the report pairs arms by seed."""

import json

import pytest

from learner.bench.returns import Arm, Study, arm_config, fingerprint, read_journal, run_study
from tests.learner.test_bench_loop import TINY

STUDY = Study("cartpole_swingup", 300, 20, (Arm("sac", "sac"), Arm("pebble", "pebble")), (0, 1), tuple(TINY))


@pytest.mark.slow  # four tiny real runs in a spawned pool
def test_a_study_runs_in_slices_and_reports_from_its_journal(tmp_path):
    first = run_study("tiny", tmp_path, arms=["sac"], study=STUDY, jobs=1, show_progress=False)
    assert [(r["method"], r["seed"]) for r in first["runs"]] == [("sac", 0), ("sac", 1)]
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    summary = run_study("tiny", tmp_path, study=STUDY, jobs=2, show_progress=False)  # the rest only
    again = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert again[:2] == lines and len(again) == 4  # sac was not run again
    assert {(r["method"], r["seed"]) for r in summary["runs"]} == {(a, s) for a in ("sac", "pebble") for s in (0, 1)}
    assert all([e["env_step"] for e in r["eval"]] == [200, 300] for r in summary["runs"])
    assert summary["methods"]["sac"]["vs_pebble"]["final_return"]["seeds"] == 2
    table = (tmp_path / "table.md").read_text()
    assert "| sac | 2 |" in table and "| pebble | 2 |" in table
    did = table.split("What the reward learner did")[1]
    assert "| pebble | 20 |" in did and "| sac | 0 | — |" in did  # both seeds used the budget; sac fits nothing
    assert (tmp_path / "eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --report-only runs nothing and writes the same summary
    again_summary = run_study("tiny", tmp_path, study=STUDY, report_only=True, show_progress=False)
    assert again_summary.pop("unfinished") == {} and again_summary.pop("incomplete") == {}
    assert again_summary == json.loads((tmp_path / "summary.json").read_text())
    # A journal made with another config is refused, naming the run
    changed = Study(**{**STUDY.__dict__, "sets": (*TINY, "hidden_dim=8")})
    with pytest.raises(ValueError, match="sac seed 0 with another config"):
        run_study("tiny", tmp_path, study=changed, show_progress=False)


def test_arms_share_seeds_and_fingerprints_ignore_threads(tmp_path):
    a = arm_config(STUDY, STUDY.arms[0], 1, threads=1)
    b = arm_config(STUDY, STUDY.arms[1], 1, threads=2)
    assert a.loop.seed == b.loop.seed == 1 and a.loop.steps == b.loop.steps == 300
    assert fingerprint(a) == fingerprint(arm_config(STUDY, STUDY.arms[0], 1, threads=2))
    assert fingerprint(a) != fingerprint(b)
    (tmp_path / "runs.jsonl").write_text('{"arm": "sac", "seed": 0, "fingerprint": "x", "result": {}}\n{"arm": "sa')
    assert list(read_journal(tmp_path)) == [("sac", 0)]  # a line torn by a kill is skipped
    with pytest.raises(ValueError, match="unknown arm 'nope'"):
        run_study("tiny", tmp_path, arms=["nope"], study=STUDY)


@pytest.mark.slow  # two tiny real runs, one of them in four slices
def test_a_run_cut_into_slices_goes_on_from_each_checkpoint(tmp_path):
    """A sliced run has the uncut run's schedule (evaluations, sessions, labels); it is not bit-identical:
    the episode in progress at a checkpoint starts over (learner/loop_state.py)."""
    from learner.bench.returns import _study_worker

    cfg = arm_config(Study(**{**STUDY.__dict__, "sets": (*TINY, "checkpoint_every=50")}), STUDY.arms[1], 0, 1)
    whole = _study_worker(cfg, str(tmp_path / "whole"), None)
    steps, result = [], {"unfinished": 0}
    while "unfinished" in result:
        result = _study_worker(cfg, str(tmp_path / "sliced"), None, slice_steps=80)
        steps.append(result.get("unfinished", result.get("steps")))
        assert len(steps) < 10
    assert steps == [80, 160, 240, 300]  # each slice went on from the last one's checkpoint

    def evals(res):
        return [(e["env_step"], e["labels_used"]) for e in res["records"] if e["event"] == "eval"]

    assert evals(result) == evals(whole) == [(200, 10), (300, 20)]  # every evaluation once, none repeated
    fb = [e["env_step"] for e in result["records"] if e["event"] == "feedback"]
    assert fb == [e["env_step"] for e in whole["records"] if e["event"] == "feedback"]
    assert result["labels_used"] == whole["labels_used"] > 0


def test_metrics_left_without_their_checkpoints_start_over(tmp_path):
    """A partial run's metrics are in git, its checkpoints are not: a clone must not append a fresh run's
    records to the old ones."""
    from learner.bench.returns import _study_worker

    cfg = arm_config(STUDY, STUDY.arms[0], 0, 1)
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.jsonl").write_text(json.dumps({"event": "eval", "env_step": 999_999}) + "\n")
    (folder / "wall_s.json").write_text(json.dumps({"wall_s": 1e6, "eval_s": 0.0}))
    result = _study_worker(cfg, str(folder), None)
    assert result["steps"] == 300 and result["wall_s"] < 1e6
    assert all(r.get("env_step", 0) <= 300 for r in result["records"])


def test_the_cpu_study_shrinks_the_papers_schedule_to_its_horizon():
    from learner.bench.returns import STUDIES, cpu_schedule

    # button-press: the paper's 5,000-step feedback and 10,000 pre-training steps over 1M, here over 50k
    assert cpu_schedule("button-press", 50_000) == ("feedback_every=250", "unsup_steps=500", "budget=400",
                                                    "queries_per_session=10", "eval_every=2500", "eval_episodes=10")
    assert cpu_schedule("walker_walk", 100_000)[:2] == ("feedback_every=4000", "unsup_steps=2000")  # 20k/10k of 500k
    study = STUDIES["cpu-button-press"]
    assert [a.name for a in study.arms] == ["sac", "pebble", "surf", "strapper-paper", "strapper"]
    assert study.seeds == (0, 1, 2, 3, 4)
    loop = arm_config(study, study.arms[1], 3, threads=1).loop
    assert (loop.steps, loop.budget, loop.feedback_every, loop.seed) == (50_000, 400, 250, 3)
    walker = arm_config(STUDIES["cpu-walker_walk"], study.arms[4], 0, threads=1).loop
    assert (walker.steps, walker.budget, walker.feedback_every, walker.unsup_steps, walker.eval_every) == (
        90_000, 100, 3600, 1800, 4500)


def test_a_run_whose_turn_comes_after_the_slice_ends_leaves_nothing(tmp_path):
    import time

    from learner.bench.returns import _study_worker

    cfg = arm_config(STUDY, STUDY.arms[0], 0, 1)
    assert _study_worker(cfg, str(tmp_path / "late"), time.time() - 1) == {"unfinished": 0}
    assert not (tmp_path / "late").exists()  # no empty folder, no step-0 checkpoint to commit


def test_a_journaled_run_with_lost_evaluations_is_left_out_and_run_again(tmp_path):
    """A metrics file replaced under a running study (a git checkout) loses what was written since; the
    run still finishes, but its curve has a hole: the report must not read it, the next slice reruns it."""
    from learner.bench.returns import missing_evals, write_report

    assert missing_evals([{"event": "eval", "env_step": s} for s in (200, 300)], 300, 200) == []
    assert missing_evals([{"event": "eval", "env_step": 200}], 300, 200) == [300]
    assert missing_evals([], 300, 0) == []  # no evaluation asked for, none missing
    cfg = arm_config(STUDY, STUDY.arms[0], 0, threads=1)
    lone = {"event": "eval", "env_step": 200, "episode_return": 1.0, "labels_used": 0}
    holed = {"arm": "sac", "seed": 0, "fingerprint": fingerprint(cfg),
             "result": {"method": "sac", "seed": 0, "records": [lone]}}  # fmt: skip
    (tmp_path / "runs.jsonl").write_text(json.dumps(holed) + "\n")
    assert write_report(STUDY, "tiny", tmp_path)["runs"] == []  # not read as a finished run
    summary = run_study("tiny", tmp_path, arms=["sac"], seeds=[0], study=STUDY, jobs=1, show_progress=False)
    assert summary["incomplete"] == {"sac 0": "journal line lacks the evaluations at env steps [300]"}
    assert [(r["method"], r["seed"]) for r in summary["runs"]] == [("sac", 0)]  # run again, the new line read
    assert [e["env_step"] for e in summary["runs"][0]["eval"]] == [200, 300]
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 2
