"""The reward benchmark: pool (twins, determinism, cache), splits, JSONL input, the CLI end to end."""

import csv
import gzip
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from app.cli.bench_reward import reward_command
from learner.bench.pairs_jsonl import PairFileError, read_pairs, write_pairs
from learner.bench.pool import PoolConfig, build_pool, cache_path, get_pool, load_pool
from learner.bench.report import COLUMNS
from learner.bench.reward import quick_config
from learner.bench.runner import Serial
from learner.bench.split import file_split, near_duplicates, pairs_of, pool_split

ENV = "button-press"  # scripted policy, no SAC run: the fastest pool to build
QUICK = quick_config()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("pools")


@pytest.fixture(scope="module")
def pool(cache):
    built, hit = get_pool(ENV, 0, QUICK.pool, cache)
    assert not hit
    return built


class Counting(Serial):
    """The serial runner, noting which fits it was given."""

    def run(self, tasks):
        tasks = list(tasks)
        self.keys = [k for k, _, _ in tasks]
        return super().run(tasks)


def _split(pool, n_lab, n_unl, seed):
    return pool_split(pool, n_lab, n_unl, seed, QUICK.test_fraction, QUICK.eval_pairs, QUICK.trap_fraction)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_trap_twins_share_their_prefix_and_differ_in_the_tail(pool):
    h, k, m = QUICK.pool.segment_length, QUICK.pool.trap_tail, QUICK.pool.margin
    assert pool.obs.shape[1] == h + 2 * m and pool.margin == m  # SURF: H + 2w steps, labeled on the centre H
    assert len(pool.trap_pairs) == QUICK.pool.trap_twins
    label = slice(m, m + h)
    for o, t in pool.trap_pairs:
        b = m + h - k  # the branch point: the last k labeled steps differ
        assert np.array_equal(pool.obs[o, :b], pool.obs[t, :b])
        assert np.array_equal(pool.actions[o, :b], pool.actions[t, :b])
        assert np.array_equal(pool.rewards[o, :b], pool.rewards[t, :b])
        assert not np.array_equal(pool.actions[o, b : m + h], pool.actions[t, b : m + h])
        assert np.abs(pool.obs[o, m + h - 1] - pool.obs[t, m + h - 1]).max() > 1e-3
        # Button-press: the original presses the button inside its labeled window, the twin misses it ...
        assert pool.successes[o, label].any() and not pool.successes[t, label].any()
        # ... and (trap_require_agreement) the dense return over the window agrees with success.
        assert pool.rewards[o, label].sum() > pool.rewards[t, label].sum()
        assert pool.group[o] == pool.group[t]
    checks = pool.meta["trap_checks"]
    assert checks["success_differs"] >= len(pool.trap_pairs)
    assert 0 < checks["return_agrees_with_success"] <= checks["success_differs"]
    # Twins are spread over the goal seeds (the split's groups), so every held-out goal holds some.
    assert set(pool.group[pool.trap_pairs[:, 0]]) == set(range(QUICK.pool.env_seeds))


def test_pool_holds_a_spread_of_behaviours(pool):
    names = list(pool.source_names)
    assert {"random", "scripted+noise0", "scripted_slow+noise0.5", "trap_twin"} <= set(names)
    assert set(np.unique(pool.source)) == set(range(len(names)))
    rets = pool.meta["behaviour_returns"]
    assert rets["scripted+noise0"] > rets["random"]
    assert pool.successes[pool.source == names.index("scripted+noise0")].any()
    assert not pool.successes[pool.source == names.index("random")].any()


def test_pool_is_deterministic_and_cached(pool, cache, tmp_path):
    again = build_pool(ENV, 0, QUICK.pool)
    for name in ("obs", "actions", "rewards", "successes", "source", "group", "trap_pairs"):
        assert np.array_equal(getattr(pool, name), getattr(again, name)), name
    other = build_pool(ENV, 1, replace(QUICK.pool, trap_twins=2))
    assert not np.array_equal(other.obs[:5], pool.obs[:5])
    path = cache_path(ENV, 0, QUICK.pool, cache)
    assert path.exists() and not list(cache.glob(".*.tmp"))
    mtime = path.stat().st_mtime_ns
    hit, was_hit = get_pool(ENV, 0, QUICK.pool, cache)
    assert was_hit and path.stat().st_mtime_ns == mtime
    assert np.array_equal(hit.obs, pool.obs) and hit.meta["trap_twins"] == pool.meta["trap_twins"]
    # The config is part of the key: a changed field misses the cache.
    assert cache_path(ENV, 0, replace(QUICK.pool, trap_tail=7), cache) != path
    assert load_pool(path).meta["env"] == ENV


def test_pool_splits_are_disjoint(pool):
    s = _split(pool, 20, 60, seed=3)
    idx = s.index
    assert len(s.labeled) == 20 and len(s.unlabeled) == 60 and s.margin == pool.margin
    key = lambda ij: {(min(a, b), max(a, b)) for a, b in ij}  # noqa: E731
    assert not key(idx["labeled"]) & key(idx["unlabeled"])
    assert len(key(idx["labeled"])) == 20 and len(key(idx["unlabeled"])) == 60
    train, test = set(idx["train_segments"]), set(idx["test_segments"])
    assert not train & test
    assert set(idx["labeled"].ravel()) <= train and set(idx["unlabeled"].ravel()) <= train
    assert set(idx["test"].ravel()) <= test
    # Meta-World's groups are goal seeds: no button position is on both sides.
    assert not set(pool.group[list(train)]) & set(pool.group[list(test)])
    assert s.test_trap.sum() == s.info["test_traps"] == sum(o in test for o, _ in pool.trap_pairs)
    # Trap twins appear among the labeled pairs at trap_fraction (rounded).
    traps = key(pool.trap_pairs)
    assert len(key(idx["labeled"]) & traps) == round(QUICK.trap_fraction * 20)
    # The same seed gives the same split; another seed another.
    assert np.array_equal(_split(pool, 20, 60, 3).index["labeled"], idx["labeled"])
    assert not np.array_equal(_split(pool, 20, 60, 4).index["test"], idx["test"])
    with pytest.raises(ValueError, match="only .* distinct pairs"):
        _split(pool, 10**6, 0, 3)


def test_held_out_near_duplicates_of_training_segments_are_dropped(pool):
    s = _split(pool, 10, 0, seed=3)
    train, test = s.index["train_segments"], s.index["test_segments"]
    assert s.info["near_duplicates_dropped"] == 0
    # Plant copies of training segments (a hair of noise) among the held-out ones.
    obs, act = pool.obs.copy(), pool.actions.copy()
    planted = test[:3]
    obs[planted] = obs[train[:3]] + 1e-4
    act[planted] = act[train[:3]]
    dup_pool = type(pool)(**{**pool._asdict(), "obs": obs, "actions": act})  # (_replace trips over __len__)
    assert near_duplicates(dup_pool, planted, train).all()
    assert not near_duplicates(dup_pool, test[3:6], train).any()
    again = _split(dup_pool, 10, 0, seed=3)
    assert again.info["near_duplicates_dropped"] == 3
    assert not set(planted) & set(again.index["test"].ravel())


def test_quick_benchmark_end_to_end(pool, cache, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(reward_command, [
        "--env", ENV, "--labels", "10,20", "--methods", "pebble,pl,strapper", "--seeds", "0,1",
        "--out", str(out), "--quick", "--cache", str(cache)])  # fmt: skip
    assert res.exit_code == 0, res.output
    rows = _rows(out / "results.csv")
    assert list(rows[0]) == list(COLUMNS)
    assert len(rows) == 2 * 3 * 2
    assert {(r["method"], int(r["labels"]), int(r["seed"])) for r in rows} == {
        (m, n, s) for m in ("pebble", "pl", "strapper") for n in (10, 20) for s in (0, 1)}
    for r in rows:
        assert 0.0 <= float(r["accuracy"]) <= 1.0 and 0.0 <= float(r["trap_accuracy"]) <= 1.0
        assert -1.0 <= float(r["spearman"]) <= 1.0
        assert int(r["unlabeled"]) == 10 * int(r["labels"])
        assert int(r["test_traps"]) > 0
        if r["method"] == "strapper":  # teacher + student, each the whole schedule
            assert int(r["updates"]) == 2 * QUICK.reward.reward_updates
        else:
            assert int(r["updates"]) == QUICK.reward.reward_updates
        assert float(r["label_accuracy"]) == 1.0  # the oracle's labels are the oracle's
        if r["method"] != "pebble" and int(r["pseudo_labels"]):
            assert 0.0 <= float(r["pseudo_label_accuracy"]) <= 1.0
    table = (out / "table.md").read_text()
    assert "| strapper |" in table and "Accuracy on trap twins" in table and "20 labels" in table
    assert "labels right" not in table  # only a noisy teacher's table says how right its labels were
    assert "vs pebble at equal updates" in table and "vs pebble at equal wall clock" in table
    curve = _rows(out / "curve.csv")
    assert {float(c["factor"]) for c in curve} == set(QUICK.curve)
    assert len(curve) == len(QUICK.curve) * 2 * 2  # pebble: every multiple, budget and seed
    for name in ("accuracy.png", "updates.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*.tmp"))


def test_bench_reward_on_a_jsonl_file(pool, tmp_path):
    rng = np.random.default_rng(0)
    ij = np.concatenate([rng.integers(0, len(pool), (80, 2)), pool.trap_pairs])
    pairs = pairs_of(pool, ij)
    trap = np.arange(len(ij)) >= 80
    path = tmp_path / "pairs.jsonl.gz"
    write_pairs(path, pairs, trap, env=ENV)
    back, back_trap, env = read_pairs(path)
    assert env == ENV and np.array_equal(back_trap, trap)
    assert np.allclose(back.left.obs, pairs.left.obs) and np.allclose(back.right.true_rewards, pairs.right.true_rewards)
    s = file_split(back, back_trap, 10, 30, seed=0, test_fraction=QUICK.test_fraction)
    sets = [set(s.index[k]) for k in ("labeled", "unlabeled", "test")]
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])
    out = tmp_path / "out"
    res = CliRunner().invoke(reward_command, ["--pool", str(path), "--labels", "10", "--methods", "pebble,cr",
                                              "--seeds", "0", "--out", str(out), "--quick",
                                              "--teacher", "mistake:eps=0.2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 and all(r["teacher"] == "mistake:eps=0.2" for r in rows)
    assert all(int(r["test_traps"]) == back_trap[s.index["test"]].sum() > 0 for r in rows)
    # ε = 0.2 flips about 2 of the 10 labels: the row says how many were right, the same for both methods.
    right = {float(r["label_accuracy"]) for r in rows}
    assert len(right) == 1 and 0.5 <= right.pop() < 1.0
    assert "labels right" in (out / "table.md").read_text()


def test_bad_jsonl_line_is_reported_with_its_number(pool, tmp_path):
    good = tmp_path / "good.jsonl"
    write_pairs(good, _split(pool, 3, 0, 0).labeled, env=ENV)
    lines = good.read_text().splitlines()
    rec = json.loads(lines[1])
    del rec["right"]["true_rewards"]
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join([lines[0], json.dumps(rec), lines[2]]) + "\n")
    with pytest.raises(PairFileError, match=r"bad\.jsonl:2: 'right\.true_rewards' is missing"):
        read_pairs(bad)
    res = CliRunner().invoke(reward_command, ["--pool", str(bad), "--out", str(tmp_path / "o"), "--quick"])
    assert res.exit_code != 0 and "bad.jsonl:2:" in res.output
    rec = json.loads(lines[2])
    rec["left"]["observations"][0][0] = float("nan")
    with gzip.open(tmp_path / "nan.jsonl.gz", "wt") as f:
        f.write(lines[0] + "\n" + lines[1] + "\n" + json.dumps(rec) + "\n")
    with pytest.raises(PairFileError, match=r"nan\.jsonl\.gz:3: 'left\.observations' holds a non-finite"):
        read_pairs(tmp_path / "nan.jsonl.gz")
    (tmp_path / "junk.jsonl").write_text(lines[0] + "\n{not json\n")
    with pytest.raises(PairFileError, match=r"junk\.jsonl:2: not JSON"):
        read_pairs(tmp_path / "junk.jsonl")


def test_cli_rejects_bad_input(tmp_path):
    runner = CliRunner()
    res = runner.invoke(reward_command, ["--env", ENV, "--methods", "pebble,rlhf", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "unknown method 'rlhf'" in res.output
    res = runner.invoke(reward_command, ["--out", str(tmp_path)])
    assert res.exit_code == 2 and "--env" in res.output
    res = runner.invoke(reward_command, ["--env", ENV, "--teacher", "sloppy", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "unknown teacher" in res.output


@pytest.mark.slow
def test_walker_twins_branch_from_a_sac_rollout():
    cfg = PoolConfig(episode_steps=100, episodes_per_behaviour=1, noise_levels=(0.0,), sac_steps=1100,
                     sac_checkpoints=2, trap_twins=3, trap_min_gap=0.0)  # fmt: skip
    p = build_pool("walker_walk", 0, cfg)
    b = cfg.margin + cfg.segment_length - cfg.trap_tail
    assert {"sac@1000+noise0", "sac@1100+noise0", "random"} <= set(p.source_names)
    assert p.obs.shape[1] == cfg.seg_len
    for o, t in p.trap_pairs:
        assert np.array_equal(p.obs[o, :b], p.obs[t, :b])
        assert not np.array_equal(p.obs[o, b + 1 :], p.obs[t, b + 1 :])


def test_scripted_rollouts_replay_exactly_on_every_meta_world_env():
    # door-open's scripted policy edits its observation in place; a stored rollout must still be what the
    # env returned, or a twin's replay (and the reward model's inputs) would not match it.
    from learner.bench.pool import _scripted_policies
    from learner.bench.twins import branch, rollout
    from learner.envs import ENVS, make_env

    for name in [n for n, info in ENVS.items() if info.family == "metaworld"]:
        env = make_env(name, seed=0)
        policy = _scripted_policies(name)[0][1]
        ep = rollout(env, policy, 40, 7, 0.1, np.random.default_rng(0))
        assert np.array_equal(env.reset(seed=7), ep.obs[0]), name
        twin = branch(env, ep, 7, 5, 30, 20, policy)  # raises when the replay diverges
        assert np.array_equal(twin.obs[:20], ep.obs[5:25]), name


@pytest.mark.slow
def test_a_goal_the_policy_never_solves_does_not_starve_the_twins():
    # door-open's scripted policy never opens the door of goal seed 6: before, that goal stayed the one with
    # fewest twins and took every try left (11 twins of 1,200 on the full pool).
    from learner.bench.pool import BARREN_EPISODES

    cfg = PoolConfig(env_seeds=7, episodes_per_behaviour=1, noise_levels=(0.0,), trap_twins=8)
    p = build_pool("door-open", 0, cfg)
    groups = p.group[p.trap_pairs[:, 0]]
    assert len(p.trap_pairs) == 8 and 6 not in groups and set(groups) == set(range(6))
    assert p.meta["trap_checks"]["tries"] > 4 * BARREN_EPISODES  # goal 6 was tried, then left


def test_same_seeds_same_results_whichever_runner(pool, cache, tmp_path):
    from learner.bench.reward import run_benchmark
    from learner.bench.runner import LocalPool

    outs = []
    for name, runner in (("serial", Serial()), ("pool", LocalPool(workers=2))):
        rows = run_benchmark(ENV, [10], ["pebble", "strapper"], [0, 1], tmp_path / name, QUICK, cache_dir=cache,
                             show_progress=False, runner=runner)  # fmt: skip
        outs.append(sorted((r["method"], r["seed"], r["accuracy"], r["pseudo_labels"], r["spearman"]) for r in rows))
    assert outs[0] == outs[1] and len(outs[0]) == 4


def test_walker_twins_branch_where_the_original_does_well():
    from learner.bench.twins import Rollout, dmc_start

    t = 250
    rewards = np.r_[np.zeros(125), np.ones(125)].astype(np.float32)  # lying for half the episode, then moving
    ep = Rollout(np.zeros((t, 2), np.float32), np.zeros((t, 1), np.float32), rewards, np.zeros(t, bool))
    rng = np.random.default_rng(0)
    starts = np.array([dmc_start(ep, 60, 5, 50, rng) for _ in range(200)])
    assert (starts >= 0).all() and (starts <= t - 60).all()
    window = np.array([rewards[s + 5 : s + 55].sum() for s in starts])
    assert np.median(window) >= 25  # windows in the moving half (median window return here: 25)


def test_a_stopped_sweep_resumes_from_its_journal_and_refuses_another_pool(pool, cache, tmp_path):
    from learner.bench.fit_log import JOURNAL
    from learner.bench.reward import run_benchmark

    def sweep(out, runner, labels=(10, 20), cfg=QUICK):
        return run_benchmark(ENV, list(labels), ["pebble", "pl"], [0], out, cfg, cache_dir=cache,
                             show_progress=False, runner=runner)  # fmt: skip

    full = sweep(tmp_path / "full", Serial())
    out = tmp_path / "stopped"
    sweep(out, Serial(), labels=(10,))  # "stopped" after the 10-label fits
    lines = (out / JOURNAL).read_text().splitlines()
    assert len(lines) == 1 + 2  # fingerprint, then one line per finished fit
    shown = run_benchmark(ENV, [10, 20], ["pebble", "pl"], [0], out, QUICK, cache_dir=cache, show_progress=False,
                          runner=Counting(), report_only=True)  # fmt: skip
    assert len(shown) == 2 and "partial: 2 of 4 fits" in (out / "table.md").read_text()
    (out / JOURNAL).write_text("\n".join(lines) + '\n{"key": [20, 0, "pebble"], "res')  # a torn last write
    again = Counting()
    rows = sweep(out, again)
    assert again.keys == [(20, 0, "pebble"), (20, 0, "pl")]  # only what was not finished
    key = lambda r: (r["labels"], r["method"])  # noqa: E731
    assert sorted(map(key, rows)) == sorted(map(key, full))
    assert [r["accuracy"] for r in sorted(rows, key=key)] == [r["accuracy"] for r in sorted(full, key=key)]
    assert len(_rows(out / "results.csv")) == 4 and len((out / JOURNAL).read_text().splitlines()) == 1 + 4
    with pytest.raises(ValueError, match="another pool, config or teacher"):
        sweep(out, Serial(), cfg=replace(QUICK, eval_pairs=QUICK.eval_pairs + 1))
    assert len((out / JOURNAL).read_text().splitlines()) == 1 + 4  # refused: changed nothing


def test_a_slice_fits_only_its_budgets_and_reports_the_whole_journal(pool, cache, tmp_path):
    from learner.bench.reward import run_benchmark

    def sweep(runner, fit_labels):
        return run_benchmark(ENV, [10, 20], ["pebble"], [0, 1], tmp_path, QUICK, cache_dir=cache, show_progress=False,
                             runner=runner, fit_labels=fit_labels)  # fmt: skip

    first = Counting()
    rows = sweep(first, {20})
    assert first.keys == [(20, 0, "pebble"), (20, 1, "pebble")] and len(rows) == 2
    assert "partial: 2 of 4 fits" in (tmp_path / "table.md").read_text()
    second = Counting()
    rows = sweep(second, {10, 20})  # the next slice: only what is missing, then the whole table
    assert second.keys == [(10, 0, "pebble"), (10, 1, "pebble")]
    assert sorted((r["labels"], r["seed"]) for r in rows) == [(10, 0), (10, 1), (20, 0), (20, 1)]
    assert "partial" not in (tmp_path / "table.md").read_text()


def test_a_run_without_pebble_is_reported_against_another_runs_pebble(pool, cache, tmp_path):
    from learner.bench.fit_log import read_journal
    from learner.bench.report import Baseline
    from learner.bench.reward import run_benchmark
    from learner.bench.stats import paired_ci

    def sweep(method, out, baseline=None):
        return run_benchmark(ENV, [10], [method], [0, 1], tmp_path / out, QUICK, cache_dir=cache, show_progress=False,
                             runner=Serial(), baseline=baseline)  # fmt: skip

    base = sweep("pebble", "base")
    journal = read_journal(tmp_path / "base")
    rows = sweep("surf", "abl", Baseline("base", "b", [r["row"] for r in journal],
                                         [c for r in journal for c in r["curve"]]))  # fmt: skip
    assert [r["method"] for r in _rows(tmp_path / "abl" / "results.csv")] == ["surf", "surf"]  # its own fits only
    lines = (tmp_path / "abl" / "table.md").read_text().splitlines()
    assert "pebble: the fits of run `base` (2 of its journal in b" in "\n".join(lines)
    acc = lambda rs: np.array([r["accuracy"] for r in sorted(rs, key=lambda r: r["seed"])])  # noqa: E731
    assert next(x for x in lines if x.startswith("| pebble |")) == f"| pebble | {acc(base).mean():.3f} |"
    d, lo, hi = paired_ci(acc(rows), acc(base))
    assert f"Δ {d:+.3f} [{lo:+.3f}, {hi:+.3f}]" in next(x for x in lines if x.startswith("| surf |"))


def test_committed_journals_keep_their_fingerprint_while_the_peer_knobs_read_the_paper():
    # The fingerprint covers journal_config: issue 24's peer knobs count only off their literal values.

    from learner.bench.reward import family_config, journal_config
    from learner.bench.tiers import TIERS, tier_config
    from learner.config import PAPER_PEER

    root, checked = Path(__file__).parents[2] / "docs" / "bench" / "reward", 0
    for tier, runs in TIERS.items():
        for r in runs:
            path = root / tier / r.name / "config.json"
            if not path.exists():
                continue
            want = json.loads(path.read_text())  # before the knobs or with them; its device is not fingerprinted
            want.pop("device", None)
            knobs = {k: v for k, v in PAPER_PEER.items() if k != "semi_peer_alpha"}
            want["semi"] = {k: v for k, v in want["semi"].items() if k not in knobs or knobs[k] != v}
            assert json.loads(json.dumps(journal_config(family_config(r.env, tier_config(r))))) == want, r.name
            checked += 1
    assert checked >= 30
    cfg = quick_config()
    bounded = journal_config(replace(cfg, semi=replace(cfg.semi, semi_peer_bounded=True)))["semi"]
    assert bounded["semi_peer_bounded"] is True and "semi_peer_ramp" not in bounded and "semi_peer_alpha" in bounded
