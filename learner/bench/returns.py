"""`preflab bench returns`: the return study (issue 24, item 4), journaled so it runs in slices.

A study is a named set of arms (a method and its ``--set`` lines) × paired seeds on one env, at one
horizon and label budget: every arm of a seed gets the same env and network seeds. Each finished
(arm, seed) run is appended to ``OUT/runs.jsonl`` with the fingerprint of its config, so the same
command resumes a stopped study (a journal of another config is refused), ``--arms`` / ``--seeds`` run
one slice of it, and ``--report-only`` rewrites ``summary.json``, ``table.md`` and ``eval.png`` from what
the journal holds. ``--minutes M`` ends a slice after M minutes: each unfinished run checkpoints
(``OUT/partial/<arm>-<seed>/``, the learner's own checkpoints and its metrics so far) and the next slice
goes on from there, so a run longer than a slice still ends. Runs are ``bench loop``'s learner,
deterministic evaluation included.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

from learner.bench import loop as bench_loop
from learner.bench.loop import _run_local, _summarise, make_config
from learner.bench.plots import plot_eval
from learner.config import RunConfig
from learner.device import resolve_device
from learner.envs import ENVS

EVAL = ("eval_every=10000", "eval_episodes=10")  # B-Pref's evaluation schedule


@dataclass(frozen=True)
class Arm:
    """One row of the study: a method and the config lines that make it this arm."""

    name: str
    method: str
    sets: tuple[str, ...] = ()


@dataclass(frozen=True)
class Study:
    """An env, a horizon, a label budget, the arms and the paired seeds."""

    env: str
    steps: int
    budget: int
    arms: tuple[Arm, ...]
    seeds: tuple[int, ...]
    sets: tuple[str, ...] = EVAL
    preset: str = "cpu"


SAC = Arm("sac", "sac")
#: The study's arms (issue 24, item 4): SAC on the true reward, pebble, surf (aligned crop starts, the default),
#: STRAPPER as Eq. peerloss reads literally, and strapper at the validation pools' pick (α = 0.1, the default).
RETURN_ARMS = (SAC, Arm("pebble", "pebble"), Arm("surf", "surf"), Arm("strapper-paper", "strapper-paper"),
               Arm("strapper", "strapper"))  # fmt: skip
STUDY_ENVS = ("button-press", "walker_walk")


def _paper_study(env: str) -> Study:
    """The paper's scale for a GPU: its preset's horizon, budget and schedule, five paired seeds."""
    from learner.config import preset

    loop = preset("paper", env).loop
    return Study(env, loop.steps, loop.budget, RETURN_ARMS, tuple(range(5)), preset="paper")


#: The CPU study's horizon per env, from its calibration (docs/benchmarks.md): 10k past the evaluation from which
#: SAC on the true reward had learned the task in both calibration seeds (button-press: success at every
#: evaluation from 40k on; walker_walk: the return level, 804 / 938, from 80k on).
CPU_HORIZON = {"button-press": 50_000, "walker_walk": 90_000}
#: One label budget per env, the paper's smallest for its family (Table hyper: 100/10 DMC, 400/10 Meta-World).
CPU_BUDGET = {"button-press": (400, 10), "walker_walk": (100, 10)}
SEEDS = tuple(range(5))


def cpu_schedule(env: str, steps: int) -> tuple[str, ...]:
    """The paper's feedback schedule shrunk to ``steps``: its feedback frequency and pre-training times
    ``steps`` / its horizon, its budget and labels per session as they are (``CPU_BUDGET``), the random
    warm-up (1,000 steps, SAC's too) unscaled; 20 evaluations over the run, B-Pref's 10 episodes."""
    from learner.config import preset

    paper = preset("paper", env).loop
    scale = steps / paper.steps
    budget, per_session = CPU_BUDGET[env]
    return (f"feedback_every={round(paper.feedback_every * scale)}", f"unsup_steps={round(paper.unsup_steps * scale)}",
            f"budget={budget}", f"queries_per_session={per_session}", f"eval_every={steps // 20}",
            "eval_episodes=10")  # fmt: skip


def _cpu_study(env: str) -> Study:
    """The study at CPU scale: the calibrated horizon, the paper's schedule scaled to it, five paired seeds."""
    steps = CPU_HORIZON[env]
    sched = cpu_schedule(env, steps)
    return Study(env, steps, CPU_BUDGET[env][0], RETURN_ARMS, SEEDS, sets=sched)


STUDIES: dict[str, Study] = {
    # SAC on the true reward, 2 seeds: where on this machine has it learned the task? (step 1) 100k steps:
    # button-press's seeds succeeded at every evaluation from 40k on at 80k, so 200k (the first plan) would
    # have spent ~1.7 h of 2 cores deciding nothing. The replay buffer keeps the first plan's 200k rows (the
    # button-press runs were checkpointed with it; it never wraps within 100k either way).
    **{f"calibrate-{env}": Study(env, 100_000, 0, (SAC,), (0, 1), sets=(*EVAL, "replay_capacity=200000"))
       for env in STUDY_ENVS},  # fmt: skip
    **{f"cpu-{env}": _cpu_study(env) for env in CPU_HORIZON},
    **{f"paper-{env}": _paper_study(env) for env in STUDY_ENVS},
}


def study_arms(study: Study, names: list[str] | None) -> list[Arm]:
    """The arms named (all when None); ValueError naming an unknown one."""
    known = {a.name: a for a in study.arms}
    bad = [n for n in names or [] if n not in known]
    if bad:
        raise ValueError(f"unknown arm {bad[0]!r}; this study has {', '.join(known)}")
    return [known[n] for n in names] if names else list(study.arms)


def arm_config(study: Study, arm: Arm, seed: int, threads: int, device: str = "cpu") -> RunConfig:
    """The run's config: the preset, the study's horizon and budget, its lines, then the arm's."""
    cfg = make_config(study.env, arm.method, seed, study.steps, study.budget, study.preset,
                      [*study.sets, *arm.sets], threads)  # fmt: skip
    return replace(cfg, loop=replace(cfg.loop, device=device))


#: Loop fields added after journals existed, and the value that leaves a journaled run's fingerprint as it
#: was (``fresh_teacher`` changes nothing for sac, pebble and surf, the arms journaled before it).
_LATER_LOOP_FIELDS = {"fresh_teacher": True}


def fingerprint(cfg: RunConfig) -> str:
    """What a journaled run must match to be reused: every config field (threads aside)."""
    d = cfg.as_dict()
    for where in ("threads", "device"):  # how and where a run computes, not what it computes
        d.get("loop", {}).pop(where, None)
    for key, value in _LATER_LOOP_FIELDS.items():
        if d.get("loop", {}).get(key) == value:
            del d["loop"][key]
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_journal(out: Path) -> dict[tuple[str, int], dict]:
    """``(arm, seed) -> journal entry`` of ``out/runs.jsonl`` (a torn last line is skipped)."""
    path = out / "runs.jsonl"
    entries: dict[tuple[str, int], dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: that run is simply run again
            entries[(e["arm"], e["seed"])] = e
    return entries


def missing_evals(records: list[dict], steps: int, every: int) -> list[int]:
    """Evaluation steps a finished run's records lack. Not empty means records were lost (a metrics file
    replaced on disk under the running study, e.g. by a git checkout): such a run is run again."""
    want = (set(range(every, steps + 1, every)) | {steps}) if every else set()
    return sorted(want - {r["env_step"] for r in records if r.get("event") == "eval"})


def _incomplete(study: Study, arm: Arm, seed: int, entry: dict) -> list[int]:
    loop = arm_config(study, arm, seed, threads=1).loop
    return missing_evals(entry["result"].get("records", []), loop.steps, loop.eval_every)


def _append(out: Path, entry: dict) -> None:
    with open(out / "runs.jsonl", "a") as f:  # one line per run, flushed and synced before the next
        f.write(json.dumps(entry, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _study_worker(cfg: RunConfig, run_dir: str, deadline: float | None, slice_steps: int | None = None) -> dict:
    """One run, from its checkpoint if a slice before left one, until it ends, ``deadline`` (epoch s)
    passes or it has taken ``slice_steps`` more steps. Finished: bench loop's result (records, timings,
    wall time over every slice). Not yet: ``{"unfinished": step}``, checkpoint and metrics left in ``run_dir``."""
    from learner.checkpoint import latest_checkpoint
    from learner.loop import Learner
    from learner.metrics import JsonlSink

    folder = Path(run_dir)
    if deadline is not None and time.time() > deadline and latest_checkpoint(folder / "checkpoints") is None:
        return {"unfinished": 0}  # the slice ended before this run's turn: nothing made, nothing to resume
    folder.mkdir(parents=True, exist_ok=True)
    part, spent_file = folder / "metrics.jsonl", folder / "wall_s.json"
    resumed = latest_checkpoint(folder / "checkpoints") is not None
    if not resumed:  # metrics without their checkpoints (a clone: checkpoints stay out of git): start over
        part.unlink(missing_ok=True)
        spent_file.unlink(missing_ok=True)
    spent = json.loads(spent_file.read_text()) if spent_file.exists() else {"wall_s": 0.0, "eval_s": 0.0}
    learner = Learner.resume(cfg, folder / "checkpoints")  # a fresh learner when there is no checkpoint
    if resumed and part.exists():  # records after the checkpoint come again: keep those up to it only
        step = learner.step_count
        kept = [x for x in part.read_text().splitlines() if x and json.loads(x).get("env_step", 0) <= step]
        part.write_text("".join(k + "\n" for k in kept))
    sink = JsonlSink(str(part), method=cfg.loop.method, seed=cfg.loop.seed)
    learner.sink = sink
    t0, eval0 = time.perf_counter(), learner.timings.get("eval", 0.0)

    def tick(n: int) -> None:
        if learner.step_count % 100 == 0 and bench_loop._progress is not None:
            with bench_loop._progress.get_lock():
                bench_loop._progress.value += 100

    start = learner.step_count

    def stop() -> bool:
        late = deadline is not None and time.time() > deadline
        return late or (slice_steps is not None and learner.step_count - start >= slice_steps)

    learner.run(progress=tick, should_stop=stop)
    sink.close()
    spent = {"wall_s": spent["wall_s"] + time.perf_counter() - t0,
             "eval_s": spent["eval_s"] + learner.timings.get("eval", 0.0) - eval0}  # fmt: skip
    spent_file.write_text(json.dumps(spent))
    if learner.step_count < cfg.loop.steps:
        return {"unfinished": learner.step_count}
    records = [json.loads(x) for x in part.read_text().splitlines() if x]
    if gap := missing_evals(records, cfg.loop.steps, cfg.loop.eval_every):
        shutil.rmtree(folder, ignore_errors=True)  # its checkpoints would resume past the lost records
        return {"restart": f"its metrics lack the evaluations at env steps {gap[:4]}{' ...' if len(gap) > 4 else ''}"}
    acc = learner.last_accuracy
    return {"method": cfg.loop.method, "seed": cfg.loop.seed, "steps": learner.step_count, **spent,
            "steps_per_s": learner.step_count / max(1e-9, spent["wall_s"] - spent["eval_s"]),
            "labels_used": learner.labels_used, "reward_accuracy": None if acc != acc else acc,
            "timings_s": learner.timings, "records": records}  # fmt: skip


def run_study(name: str, out: str | Path, arms: list[str] | None = None, seeds: list[int] | None = None,
              jobs: int = 0, report_only: bool = False, show_progress: bool = True,
              study: Study | None = None, minutes: float | None = None, device: str = "cpu") -> dict:  # fmt: skip
    """Run the (arm, seed) runs of study ``name`` the journal lacks (for at most ``minutes``; unfinished
    runs go on in the next slice) on ``device``, then write the report from the journal. ``study`` overrides
    the registry (tests). Returns the summary, with ``unfinished``: ``{"arm seed": env step}``."""
    study = study or STUDIES[name]
    resolve_device(device)  # a machine without the GPU asked for fails here, before any run starts
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = study_arms(study, arms)
    seeds = list(study.seeds) if seeds is None else seeds
    journal = read_journal(out)
    todo, incomplete = [], {}
    for seed in seeds:
        for arm in chosen:
            cfg = arm_config(study, arm, seed, threads=1)
            fp = fingerprint(cfg)
            done = journal.get((arm.name, seed))
            if done is not None and done["fingerprint"] != fp:
                raise ValueError(f"{out / 'runs.jsonl'} holds {arm.name} seed {seed} with another config "
                                 "(use another --out, or delete that line)")  # fmt: skip
            if done is not None and (gap := _incomplete(study, arm, seed, done)):
                incomplete[f"{arm.name} {seed}"] = f"journal line lacks the evaluations at env steps {gap[:4]}"
                done = None  # run again; the new line supersedes it (read_journal keeps the last)
            if done is None and not report_only:
                todo.append((arm, seed, cfg, fp))
    unfinished: dict[str, int] = {}
    if todo:
        jobs = jobs or min(len(todo), os.cpu_count() or 1)
        threads = max(1, (os.cpu_count() or 1) // jobs)
        deadline = None if minutes is None else time.time() + 60 * minutes
        tasks = [((arm.name, seed), _study_worker, (arm_config(study, arm, seed, threads, device),
                                                     str(_partial(out, arm.name, seed, fp)), deadline))
                 for arm, seed, _, fp in todo]  # fmt: skip
        fps = {(arm.name, seed): fp for arm, seed, _, fp in todo}
        for (arm_name, seed), result in _run_local(tasks, jobs, study.steps * len(todo), show_progress):
            if isinstance(result, Exception):
                raise RuntimeError(f"{arm_name} seed {seed} failed: {result}") from result
            if "restart" in result:
                incomplete[f"{arm_name} {seed}"] = result["restart"]
                unfinished[f"{arm_name} {seed}"] = 0
                continue
            if "unfinished" in result:
                unfinished[f"{arm_name} {seed}"] = result["unfinished"]
                continue
            _append(out, {"arm": arm_name, "seed": seed, "fingerprint": fps[(arm_name, seed)], "result": result})
            shutil.rmtree(_partial(out, arm_name, seed, fps[(arm_name, seed)]), ignore_errors=True)
    return {**write_report(study, name, out), "unfinished": unfinished, "incomplete": incomplete}


def _partial(out: Path, arm: str, seed: int, fp: str) -> Path:
    """Where an unfinished run keeps its checkpoints and metrics (the fingerprint: a new config starts over)."""
    return out / "partial" / f"{arm}-{seed}-{fp}"


def write_report(study: Study, name: str, out: Path) -> dict:
    """summary.json, table.md and eval.png from the journal; runs are named by arm, not by method."""
    journal = read_journal(out)
    order = [(a.name, s) for s in study.seeds for a in study.arms
             if (a.name, s) in journal and not _incomplete(study, a, s, journal[(a.name, s)])]  # fmt: skip
    runs, records = [], []
    for arm, seed in order:
        result = dict(journal[(arm, seed)]["result"])
        records += [{**r, "method": arm} for r in result.pop("records")]
        runs.append({**result, "method": arm, "arm_method": result["method"]})
    arms = [{"name": a.name, "method": a.method, "sets": list(a.sets)} for a in study.arms]
    summary = {"study": name, "env": study.env, "steps": study.steps, "budget": study.budget, "arms": arms,
               **_summarise(records, runs)}
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    os.replace(tmp, out / "summary.json")
    (out / "table.md").write_text(markdown(summary))
    if records:
        plot_eval(records, out / "eval.png", title=f"{name}: {study.env}, {study.steps:,} steps, evaluation",
                  success=ENVS[study.env].family == "metaworld")  # fmt: skip
    return summary


def _fmt(x: dict | None, key: str = "mean") -> str:
    if not x or x.get(key) is None:
        return "—"
    lo, hi = x.get(f"{key}_ci", [None, None])
    return f"{x[key]:.3g}" + (f" [{lo:.3g}, {hi:.3g}]" if lo is not None else "")


def markdown(summary: dict) -> str:
    """One row per arm: final return / success (mean and IQM, 95 % CIs), AUC, Δ vs pebble, wall time."""
    head = f"# {summary['study']} ({summary['env']}, {summary['steps']:,} steps, budget {summary['budget']})"
    lines = [head, "",
             "Deterministic evaluation (mean action, true reward); bootstrap 95 % CIs over seeds; Δ paired by seed.",
             "",
             "| arm | seeds | final return | IQM | final success | AUC (return) | Δ final return vs pebble | "
             "Δ final success vs pebble | Δ AUC vs pebble | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    walls: dict[str, list[float]] = {}
    for r in summary["runs"]:
        walls.setdefault(r["method"], []).append(r["wall_s"])
    for arm, m in summary["methods"].items():
        fr = m.get("final_return", {})
        deltas = [_delta(m.get("vs_pebble", {}).get(k)) for k in ("final_return", "final_success", "auc")]
        lines.append(f"| {arm} | {fr.get('seeds', 0)} | {_fmt(fr)} | {_fmt(fr, 'iqm')} | "
                     f"{_fmt(m.get('final_success'))} | {_fmt(m.get('auc'))} | {' | '.join(deltas)} | "
                     f"{sum(walls.get(arm, [])):,.0f} |")  # fmt: skip
    return "\n".join(lines + ["", *_what_it_did(summary)]) + "\n"


def _delta(vs: dict | None) -> str:
    """A paired difference as "+d [lo, hi] verdict", or — without one."""
    if not vs or vs["ci"][0] is None:
        return "—"
    return f"{vs['diff']:+.3g} [{vs['ci'][0]:+.3g}, {vs['ci'][1]:+.3g}] {vs['verdict']}"


def _mean(values: list) -> float | None:
    kept = [float(v) for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def _what_it_did(summary: dict) -> list[str]:
    """Per arm, means over seeds: labels used, the last fit's reward accuracy on held-out pairs, pseudo-labels
    kept per session and how many agreed with the true reward, the student's lowest train accuracy."""
    lines = ["What the reward learner did (means over seeds; pseudo-labels per session, their agreement with "
             "the true reward; the lowest train accuracy of any session's fit):", "",
             "| arm | labels used | final reward accuracy | pseudo-labels / session | their accuracy | "
             "lowest train accuracy |", "|---|---|---|---|---|---|"]  # fmt: skip
    by_arm: dict[str, list[dict]] = {}
    for r in summary["runs"]:
        by_arm.setdefault(r["method"], []).append(r)
    for arm, runs in by_arm.items():
        sessions = [s for r in runs for s in r.get("sessions", [])]
        lowest = [min((s["train_accuracy"] for s in r.get("sessions", []) if s.get("train_accuracy") is not None),
                      default=None) for r in runs]  # fmt: skip
        cells = [_mean([r.get("labels_used") for r in runs]), _mean([r.get("reward_accuracy") for r in runs]),
                 _mean([s.get("pseudo_labels") for s in sessions]),
                 _mean([s.get("pseudo_label_accuracy") for s in sessions]), _mean(lowest)]  # fmt: skip
        lines.append(f"| {arm} | " + " | ".join("—" if c is None else f"{c:.3g}" for c in cells) + " |")
    return lines
