"""The reward benchmark's tiers: named sets of runs that reproduce a table of docs/benchmarks.md each.

``preflab bench reward --tier NAME --out DIR`` runs every run of the tier into ``DIR/<run>/`` and
writes ``DIR/tier.json`` (the runs, their wall time). The tiers:

- ``validation``: pebble's accuracy against updates on the validation pools (pool seed 1), which the
  schedule in ``learner.config.REWARD_SCHEDULES`` was chosen from; the τ / α sweeps; the crop-start
  pair the default was chosen from, and α again with those starts; the peer-term variants of issue 24
  (``peer-*-aligned-*``: literal, bounded, warm-up + ramp, labeled-size unlabeled batch, α = 0.1).
- ``main``: walker_walk and button-press, all seven methods, 50-1000 labels, 10 paired seeds, oracle;
  and strapper with the validation sweep's α = 0.5 on the same seeds.
- ``ablation``: aligned crop starts (the default) for the five crop methods on the main tier's pools,
  paired with the main tier, which runs SURF's independent per-side starts (the reference); and strapper
  with the α those starts picked on the validation pools (0.1).
- ``breadth``: four more envs (pebble, surf, strapper; 50/200/1000 labels; 5 seeds), surf and strapper
  there again with the ablation's picks (aligned starts, α = 0.1), and B-Pref's mistake (ε = 0.1) and
  stochastic teachers on walker_walk and button-press.
- ``size``: the paper's reward nets (3 × 256×3, batch 128, μ = 4), pebble/surf/strapper, 5 seeds.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from learner.bench.fit_log import read_journal
from learner.bench.report import Baseline
from learner.bench.reward import DEFAULT_METHODS, BenchConfig, paper_config, run_benchmark
from learner.bench.runner import Runner
from learner.config import PAPER_PEER, reward_schedule
from learner.envs import ENVS

MAIN_ENVS = ("walker_walk", "button-press")
BREADTH_ENVS = ("quadruped_walk", "window-open", "door-open", "drawer-open")
BUDGETS = (50, 100, 200, 500, 1000)
TEN, FIVE = tuple(range(10)), tuple(range(5))
_CROP_METHODS = ("surf", "strapper", "cr", "fixmatch", "ns")


@dataclass(frozen=True)
class TierRun:
    """One ``run_benchmark`` call of a tier."""

    name: str
    env: str
    methods: tuple[str, ...]
    labels: tuple[int, ...]
    seeds: tuple[int, ...]
    teacher: str = "oracle"
    paper: bool = False
    sets: dict = field(default_factory=dict)
    """BenchConfig / SemiConfig / RewardConfig fields (by name) changed for this run."""
    aligned_crops: bool = False
    """Crop starts: SURF's, one per side (False: the reference the paper's comparison runs, and what every
    tier but the ablation was journaled with), or one per pair (PrefLab's default, chosen on the validation pools)."""
    pebble_from: str = ""
    """``tier/run`` whose pebble a run without one is reported against (same env, pool, seeds, reward config),
    read from that run's journal: ``OUT/run`` in this tier, or ``OUT/../tier/run`` (tiers' outputs are siblings)."""


def _validation() -> list[TierRun]:
    runs = [TierRun(f"schedule-{e}", e, ("pebble",), BUDGETS, FIVE,
                    sets={"pool_seed": 1, "reward_updates": 200, "reward_update_epochs": 0.0,
                          "curve": (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)}) for e in MAIN_ENVS]  # fmt: skip
    for e in MAIN_ENVS:
        for tau in (0.9, 0.95, 0.99):
            runs.append(TierRun(f"tau{tau:g}-{e}", e, ("surf", "strapper"), (50, 200), FIVE,
                                sets={"pool_seed": 1, "semi_threshold": tau}))  # fmt: skip
        for alpha in (0.0, 0.1, 0.5):  # α = 1 is the τ sweep's strapper at its τ
            runs.append(TierRun(f"alpha{alpha:g}-{e}", e, ("strapper",), (50, 200), FIVE,
                                sets={"pool_seed": 1, "semi_peer_alpha": alpha}))  # fmt: skip
        # The crop starts (SemiConfig.semi_crop_aligned's default was chosen from this pair), then α again with
        # the chosen starts: the sweep above ran with SURF's per-side ones. α = 1 is strapper in aligned-{e}.
        for aligned in (False, True):
            runs.append(TierRun(f"{'aligned' if aligned else 'independent'}-{e}", e, _CROP_METHODS, (50, 200),
                                FIVE, sets={"pool_seed": 1}, aligned_crops=aligned))  # fmt: skip
        for alpha in (0.0, 0.1, 0.5):
            runs.append(TierRun(f"alpha{alpha:g}-aligned-{e}", e, ("strapper",), (50, 200), FIVE,
                                sets={"pool_seed": 1, "semi_peer_alpha": alpha}, aligned_crops=True))  # fmt: skip
        runs += _peer_runs(e)
        runs += _converge_runs(e)
    return runs


#: Multiples of the family's update schedule the chosen strapper (α = 0.1, aligned) is refit at: with its own
#: ×1 (``alpha0.1-aligned-{env}``) they are its accuracy-vs-updates curve (issue 24: convergence of the pick).
CONVERGE_FACTORS = (0.5, 2.0)


def _converge_runs(env: str) -> list[TierRun]:
    """strapper at α = 0.1 with aligned starts, refit at ``CONVERGE_FACTORS`` × the schedule's updates."""
    updates, epochs = reward_schedule(ENVS[env].family)
    return [TierRun(f"converge-x{f:g}-alpha0.1-aligned-{env}", env, ("strapper",), (50, 200), FIVE,
                    sets={"pool_seed": 1, "semi_peer_alpha": 0.1, "reward_updates": round(f * updates),
                          "reward_update_epochs": f * epochs}, aligned_crops=True)
            for f in CONVERGE_FACTORS]  # fmt: skip


#: The peer-term variants of issue 24 (a peer term that cannot outweigh the labels), each on top of Eq. peerloss
#: read literally: ``SemiConfig`` fields by name.
PEER_VARIANTS: dict[str, dict] = {
    "bounded": {"semi_peer_bounded": True},
    "bounded-ramp": {"semi_peer_bounded": True, "semi_peer_warmup": 0.1, "semi_peer_ramp": 0.2},
    "bounded-labeled": {"semi_peer_bounded": True, "semi_unlabeled_batch": "labeled"},
    "bounded-ramp-labeled": {"semi_peer_bounded": True, "semi_peer_warmup": 0.1, "semi_peer_ramp": 0.2,
                             "semi_unlabeled_batch": "labeled"},
    "alpha0.1": {"semi_peer_alpha": 0.1},  # the ablation's pick (alpha0.1-aligned-*), pinned like the rest
    # α = 0.1 still let the live loop's student drift off its labels (train 0.70-0.93 on cartpole): the bound
    # with it, added after that run (docs/benchmarks.md, "The live loop").
    "bounded-alpha0.1": {"semi_peer_bounded": True, "semi_peer_alpha": 0.1},
}  # fmt: skip


def _peer_runs(env: str) -> list[TierRun]:
    """The peer-term sweep on the validation pools, paired with aligned-{env} (aligned starts, 50/200 labels, five
    seeds): ``strapper-paper`` (the literal form), then strapper with every peer knob pinned (PAPER_PEER plus the
    variant) so a run keeps its meaning when strapper's defaults change."""
    runs = [TierRun(f"peer-paper-aligned-{env}", env, ("strapper-paper",), (50, 200), FIVE, sets={"pool_seed": 1},
                    aligned_crops=True)]  # fmt: skip
    for name, knobs in PEER_VARIANTS.items():
        runs.append(TierRun(f"peer-{name}-aligned-{env}", env, ("strapper",), (50, 200), FIVE,
                            sets={"pool_seed": 1, **PAPER_PEER, **knobs}, aligned_crops=True))  # fmt: skip
    return runs


TIERS: dict[str, list[TierRun]] = {
    "validation": _validation(),
    "main": [TierRun(f"main-{e}", e, DEFAULT_METHODS, BUDGETS, TEN) for e in MAIN_ENVS]
    # α = 0.5 won the validation sweep (button-press, 50 labels: +0.055 over α = 1); the paper's α = 1 stays
    # the default, so the tuned value is its own row, on the same seeds (paired with the table above).
    + [TierRun(f"main-{e}-alpha0.5", e, ("strapper",), BUDGETS, TEN, sets={"semi_peer_alpha": 0.5},
               pebble_from=f"main/main-{e}") for e in MAIN_ENVS],
    "ablation": [TierRun(f"aligned-{e}", e, ("surf", "strapper"), BUDGETS, TEN, aligned_crops=True,
                         pebble_from=f"main/main-{e}") for e in MAIN_ENVS]
    # cr, fixmatch and ns were added after surf and strapper had run: their own runs, so those journals stay valid.
    + [TierRun(f"aligned-{e}-more", e, ("cr", "fixmatch", "ns"), BUDGETS, TEN, aligned_crops=True,
               pebble_from=f"main/main-{e}") for e in MAIN_ENVS]
    # α = 0.1 is the validation tier's pick with aligned starts (alpha*-aligned-*); the paper's α = 1 stays the
    # default (the issue fixes it), so the pick is reported on the test pools as its own row, paired with the above.
    + [TierRun(f"aligned-{e}-alpha0.1", e, ("strapper",), BUDGETS, TEN, sets={"semi_peer_alpha": 0.1},
               aligned_crops=True, pebble_from=f"main/main-{e}") for e in MAIN_ENVS],
    "breadth": [TierRun(f"breadth-{e}", e, ("pebble", "surf", "strapper"), (50, 200, 1000), FIVE)
                for e in BREADTH_ENVS]
    # The ablation's picks (aligned starts; α = 0.1), chosen on walker's and button-press's validation pools, on
    # envs they were not chosen on: paired with the row above (same seeds, splits and pebble).
    + [TierRun(f"breadth-{e}-tuned", e, ("surf", "strapper"), (50, 200, 1000), FIVE,
               sets={"semi_peer_alpha": 0.1}, aligned_crops=True, pebble_from=f"breadth/breadth-{e}")
       for e in BREADTH_ENVS]
    + [TierRun(f"{t.split(':')[0]}-{e}", e, ("pebble", "surf", "strapper"), (50, 200, 1000), FIVE, teacher=t)
       for t in ("mistake:eps=0.1", "stochastic") for e in MAIN_ENVS],
    "size": [TierRun(f"paper-{e}", e, ("pebble", "surf", "strapper"), (50, 200, 1000), FIVE, paper=True)
             for e in MAIN_ENVS],
}  # fmt: skip


#: strapper's α in every tier run that does not set one: the default when the tiers ran (Eq. peerloss's).
TIER_ALPHA = PAPER_PEER["semi_peer_alpha"]


def tier_config(run: TierRun) -> BenchConfig:
    """The BenchConfig of one tier run: the cpu (or paper) sizes with ``run.sets`` applied."""
    cfg = paper_config() if run.paper else BenchConfig()
    # Every tier ran with α = 1 as strapper's default; the default's later change (to the validation's 0.1) must not
    # change what their journals hold, so α = 1 stays their base and a row that wants another α says so.
    cfg = replace(cfg, semi=replace(cfg.semi, semi_peer_alpha=TIER_ALPHA))
    for key, value in {"semi_crop_aligned": run.aligned_crops, **run.sets}.items():
        for part in ("semi", "reward"):
            sub = getattr(cfg, part)
            if hasattr(sub, key):
                cfg = replace(cfg, **{part: replace(sub, **{key: value})})
                break
        else:
            cfg = replace(cfg, **{key: value})
    return cfg


def baseline_of(run: TierRun, tier: str, out: Path) -> Baseline | None:
    """The pebble fits ``run`` is reported against (``run.pebble_from``), from that run's journal."""
    if not run.pebble_from:
        return None
    base_tier, base_run = run.pebble_from.split("/")
    where = (out if base_tier == tier else out.parent / base_tier) / base_run
    results = read_journal(where)
    return Baseline(base_run, str(where), [r["row"] for r in results], [c for r in results for c in r["curve"]])


def run_tier(name: str, out: str | Path, runner: Runner | None = None, cache_dir: str | Path | None = None,
             only: tuple[str, ...] = (), report_only: bool = False,
             labels: tuple[int, ...] = (), device: str = "cpu") -> list[dict]:  # fmt: skip
    """Every run of tier ``name`` (or the ``only`` ones) into ``out/<run>/``; returns their summaries.
    ``labels``: fit only these budgets now (a slice; each run's report still covers its whole journal);
    ``device``: where the fits compute (journals do not record it)."""
    if name not in TIERS:
        raise ValueError(f"unknown tier {name!r}; choose one of {', '.join(TIERS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "tier.json"
    # Runs done by earlier calls (``--only`` a few at a time) stay in the log; a rerun replaces its entry.
    earlier = json.loads(log.read_text())["runs"] if log.exists() else []
    done = []
    for run in TIERS[name]:
        if only and run.name not in only:
            continue
        t0 = time.perf_counter()
        rows = run_benchmark(run.env, list(run.labels), list(run.methods), list(run.seeds), out / run.name,
                             replace(tier_config(run), device=device), teacher=run.teacher, cache_dir=cache_dir,
                             runner=runner, report_only=report_only, fit_labels=labels or None,
                             baseline=baseline_of(run, name, out))  # fmt: skip
        if report_only:  # the log keeps the wall time of the runs that fitted
            done.append({"name": run.name, "fits": len(rows), "wall_s": round(time.perf_counter() - t0, 1)})
            continue
        done.append({**asdict(run), "fits": len(rows), "wall_s": round(time.perf_counter() - t0, 1)})
        names = {d["name"] for d in done}
        runs = [r for r in earlier if r["name"] not in names] + done
        tmp = log.with_name(".tier.json.tmp")
        tmp.write_text(json.dumps({"tier": name, "runs": runs}, indent=2, default=str))
        tmp.replace(log)
    return done
