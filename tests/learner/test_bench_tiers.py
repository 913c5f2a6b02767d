"""The benchmark tiers: every run names real envs, methods and config fields; sets reach the config."""

import pytest

from learner.bench.tiers import TIERS, run_tier, tier_config
from learner.envs import ENVS
from learner.semi import METHODS
from learner.teachers import make_teacher


@pytest.mark.parametrize("name", sorted(TIERS))
def test_tier_runs_are_well_formed(name):
    runs = TIERS[name]
    assert runs and len({r.name for r in runs}) == len(runs)
    for r in runs:
        assert r.env in ENVS and set(r.methods) <= set(METHODS)
        make_teacher(r.teacher, 0)
        cfg = tier_config(r)  # every `sets` key lands on a real field
        for key, value in r.sets.items():
            holder = next(o for o in (cfg.semi, cfg.reward, cfg) if hasattr(o, key))
            assert getattr(holder, key) == value


def test_tiers_keep_the_alpha_they_ran_with_when_the_default_moves():
    from learner.bench.reward import BenchConfig, journal_config

    assert BenchConfig().semi.semi_peer_alpha == 0.1  # strapper's default since issue 24's validation sweep
    for runs in TIERS.values():
        for r in runs:
            want = r.sets.get("semi_peer_alpha", 1.0)  # Eq. peerloss's α was the default when every tier ran
            assert journal_config(tier_config(r))["semi"]["semi_peer_alpha"] == want


def test_tier_sizes_match_the_issue():
    main = TIERS["main"]
    assert {r.env for r in main} == {"walker_walk", "button-press"}
    full = [r for r in main if not r.sets]
    assert len(full) == 2 and all(len(r.methods) == 7 and r.labels == (50, 100, 200, 500, 1000)
                                  and len(r.seeds) >= 10 for r in full)  # fmt: skip
    assert all(r.seeds == full[0].seeds and r.labels == full[0].labels for r in main)  # paired with the table
    size = TIERS["size"]
    cfg = tier_config(size[0])
    assert (cfg.reward.reward_hidden_dim, cfg.reward.reward_hidden_depth, cfg.reward.reward_batch_size,
            cfg.semi.semi_mu) == (256, 3, 128, 4)  # fmt: skip
    assert {r.teacher for r in TIERS["breadth"]} == {"oracle", "mistake:eps=0.1", "stochastic"}
    assert all(r.sets["pool_seed"] == 1 for r in TIERS["validation"])  # chosen on the validation pool only


def test_unknown_tier_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown tier 'huge'"):
        run_tier("huge", tmp_path)


def test_the_ablation_differs_from_the_main_tier_in_its_crops_and_alpha_pick_only():
    from dataclasses import replace

    main = {r.env: r for r in TIERS["main"] if not r.sets}
    for r in TIERS["ablation"]:
        twin = main[r.env]
        assert r.aligned_crops and not twin.aligned_crops
        assert set(r.methods) <= set(twin.methods) and r.seeds == twin.seeds and r.labels == twin.labels
        a, b = tier_config(r), tier_config(twin)
        assert a.semi.semi_crop_aligned and not b.semi.semi_crop_aligned
        assert set(r.sets) <= {"semi_peer_alpha"}  # the one knob an ablation row may add: the validation's α pick
        unset = replace(a.semi, semi_crop_aligned=False, semi_peer_alpha=b.semi.semi_peer_alpha)
        assert replace(a, semi=unset) == b
        assert a.semi.semi_peer_alpha == r.sets.get("semi_peer_alpha", b.semi.semi_peer_alpha)
    # The other tiers keep SURF's per-side starts, as the main tier they are compared with (and were journaled with),
    # but for breadth's "-tuned" rows, which differ from their breadth row in the ablation's two picks only.
    for name in ("main", "breadth", "size"):
        assert not any(tier_config(r).semi.semi_crop_aligned for r in TIERS[name] if not r.name.endswith("-tuned"))
    # The validation tier chose the default from both, so there a run's name says which starts it has.
    assert all(tier_config(r).semi.semi_crop_aligned == ("aligned" in r.name) for r in TIERS["validation"])


def test_breadth_tuned_rows_differ_from_their_breadth_row_in_the_two_picks_only():
    from dataclasses import replace

    breadth = {r.name: r for r in TIERS["breadth"]}
    tuned = [r for r in TIERS["breadth"] if r.name.endswith("-tuned")]
    assert {r.env for r in tuned} == {r.env for r in TIERS["breadth"] if r.name.startswith("breadth-")}
    for r in tuned:
        twin = breadth[r.name.removesuffix("-tuned")]
        assert set(r.methods) < set(twin.methods) and (r.seeds, r.labels, r.teacher) == (twin.seeds, twin.labels,
                                                                                       twin.teacher)  # fmt: skip
        a, b = tier_config(r), tier_config(twin)
        assert (a.semi.semi_crop_aligned, a.semi.semi_peer_alpha) == (True, 0.1)
        assert replace(a, semi=replace(a.semi, semi_crop_aligned=False, semi_peer_alpha=b.semi.semi_peer_alpha)) == b


def test_the_aligned_alpha_sweep_pairs_with_the_crop_choice():
    from dataclasses import replace

    runs = {r.name: r for r in TIERS["validation"]}
    for env in ("walker_walk", "button-press"):
        base, indep = runs[f"aligned-{env}"], runs[f"independent-{env}"]
        assert "strapper" in base.methods and base.methods == indep.methods
        assert replace(tier_config(indep), semi=replace(tier_config(indep).semi, semi_crop_aligned=True)) == \
            tier_config(base)
        for a in (0.0, 0.1, 0.5):
            r = runs[f"alpha{a:g}-aligned-{env}"]
            assert (r.methods, r.labels, r.seeds) == (("strapper",), base.labels, base.seeds)
            cfg = tier_config(r)
            assert cfg.semi.semi_peer_alpha == a and replace(cfg, semi=replace(cfg.semi, semi_peer_alpha=1.0)) == \
                tier_config(base)  # α is all that differs from the α = 1 strapper of aligned-{env}


def test_every_oracle_run_without_pebble_is_reported_against_a_pebble_it_pairs_with():
    from dataclasses import replace

    for tier, runs in TIERS.items():
        for r in runs:
            if "pebble" in r.methods or tier == "validation":  # the validation sweeps compare their values
                assert not r.pebble_from
                continue
            base_tier, base_name = r.pebble_from.split("/")
            base = next(b for b in TIERS[base_tier] if b.name == base_name)
            assert "pebble" in base.methods and (base.env, base.teacher) == (r.env, r.teacher)
            assert set(r.seeds) <= set(base.seeds) and set(r.labels) <= set(base.labels)
            a, b = tier_config(r), tier_config(base)
            # Pool, split and reward schedule equal; they differ in crop starts and α, which pebble does not read.
            assert replace(a, semi=replace(a.semi, semi_crop_aligned=b.semi.semi_crop_aligned,
                                           semi_peer_alpha=b.semi.semi_peer_alpha)) == b  # fmt: skip


def test_a_baseline_is_read_from_the_named_runs_journal_beside_this_tier(tmp_path):
    from learner.bench.fit_log import FitLog
    from learner.bench.tiers import baseline_of

    run = next(r for r in TIERS["ablation"] if r.pebble_from == "main/main-walker_walk")
    assert baseline_of(run, "ablation", tmp_path / "ablation").rows == []  # nothing there yet: no rows
    (tmp_path / "main" / "main-walker_walk").mkdir(parents=True)
    log = FitLog(tmp_path / "main" / "main-walker_walk", "print")
    row = {"method": "pebble", "labels": 50, "seed": 0, "accuracy": 0.9}
    log.add((50, 0, "pebble"), {"row": row, "curve": [{"labels": 50, "seed": 0, "factor": 1.0}]})
    got = baseline_of(run, "ablation", tmp_path / "ablation")
    assert (got.name, got.rows, len(got.curve)) == ("main-walker_walk", [row], 1)
    assert baseline_of(next(r for r in TIERS["main"] if r.name == "main-walker_walk"), "main", tmp_path) is None


def test_the_peer_sweep_pairs_with_aligned_strapper_and_pins_every_knob():
    from dataclasses import replace

    from learner.bench.tiers import PEER_VARIANTS
    from learner.config import PAPER_PEER

    runs = {r.name: r for r in TIERS["validation"]}
    for env in ("walker_walk", "button-press"):
        base = runs[f"aligned-{env}"]  # strapper at α = 1 with aligned starts: what every variant pairs with
        peer = [r for r in runs.values() if r.name.startswith("peer-") and r.env == env]
        assert len(peer) <= 7 and {r.name for r in peer} == {f"peer-{v}-aligned-{env}" for v in
                                                             ("paper", *PEER_VARIANTS)}  # fmt: skip
        for r in peer:
            assert (r.labels, r.seeds, r.teacher, r.aligned_crops) == (base.labels, base.seeds, base.teacher, True)
            cfg = tier_config(r)
            # The peer knobs are all that differs from aligned-{env} (pool, split, schedule, τ, crops equal).
            assert replace(cfg, semi=replace(cfg.semi, **PAPER_PEER)) == tier_config(base)
        paper = runs[f"peer-paper-aligned-{env}"]
        assert paper.methods == ("strapper-paper",) and tier_config(paper) == tier_config(base)
        for name, knobs in PEER_VARIANTS.items():
            r = runs[f"peer-{name}-aligned-{env}"]
            assert r.methods == ("strapper",) and set(PAPER_PEER) <= set(r.sets)  # pinned: defaults may change
            assert {k: getattr(tier_config(r).semi, k) for k in PAPER_PEER} == {**PAPER_PEER, **knobs}
    assert PEER_VARIANTS["bounded-ramp"] == {"semi_peer_bounded": True, "semi_peer_warmup": 0.1, "semi_peer_ramp": 0.2}
