"""Sweeps on a real local Ray (issue 13): the same seeds give the same results as the local pool,
the pool is shipped through the object store, and a failed task is named while the rest is kept."""

import csv
import json

import pytest
from click.testing import CliRunner

ray = pytest.importorskip("ray")

from app.cli import cli  # noqa: E402
from learner.bench.pool import get_pool  # noqa: E402
from learner.bench.ray_runner import RayRunner  # noqa: E402
from learner.bench.reward import Source, fit_task, quick_config, run_benchmark  # noqa: E402
from learner.bench.runner import LocalPool  # noqa: E402
from learner.bench.task import Shared  # noqa: E402

ENV = "button-press"
QUICK = quick_config()
TINY_LOOP = ["--set", "seed_steps=50", "--set", "unsup_steps=50", "--set", "feedback_every=100",
             "--set", "segment_length=10", "--set", "hidden_dim=16", "--set", "batch_size=16",
             "--set", "reward_hidden_dim=16", "--set", "reward_updates=10",
             "--set", "reward_update_epochs=0", "--set", "eval_pairs=16", "--set", "eval_episodes=1"]  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module: runners find it started and leave it running."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    cache = tmp_path_factory.mktemp("pools")
    get_pool(ENV, 0, QUICK.pool, cache)
    return cache


def _table(path):
    """results.csv without its wall-clock column (the one thing a runner may change)."""
    with open(path) as f:
        return [{k: v for k, v in row.items() if k != "fit_s"} for row in csv.DictReader(f)]


def test_ray_and_the_local_pool_write_the_same_results_csv(local_ray, cache, tmp_path):
    outs = {}
    for name, runner in (("local", LocalPool(workers=2)), ("ray", RayRunner())):
        run_benchmark(ENV, [10, 20], ["pebble", "strapper"], [0, 1], tmp_path / name, QUICK, cache_dir=cache,
                      show_progress=False, runner=runner)  # fmt: skip
        outs[name] = _table(tmp_path / name / "results.csv")
    assert len(outs["local"]) == 8
    assert outs["ray"] == outs["local"]
    assert {r["method"] for r in outs["ray"]} == {"pebble", "strapper"}


def test_a_ray_task_uses_the_shipped_pool_not_this_hosts_cache(local_ray, cache, tmp_path):
    pool, hit = get_pool(ENV, 0, QUICK.pool, cache)
    assert hit
    # A source whose cache folder does not exist here: a task that read (or built) the pool from it
    # would create the folder.
    elsewhere = tmp_path / "no-such-cache"
    source = Source(ENV, 0, QUICK.pool, str(elsewhere), None)
    shared = Shared(pool)
    tasks = [((s,), fit_task, (source, "pebble", 10, s, QUICK, "oracle", shared)) for s in (0, 1)]
    results = dict(RayRunner().run(tasks))
    assert not elsewhere.exists()
    local = fit_task(Source(ENV, 0, QUICK.pool, str(cache), None), "pebble", 10, 0, QUICK, "oracle")
    assert results[(0,)]["row"]["accuracy"] == local["row"]["accuracy"]
    assert results[(1,)]["row"]["accuracy"] != results[(0,)]["row"]["accuracy"]  # seeds matter


def test_a_failed_ray_task_is_named_and_the_rest_come_back(local_ray):
    tasks = [(("task", x), int, (x,)) for x in ("1", "two", "3")]
    got = dict(RayRunner().run(tasks))
    assert got[("task", "1")] == 1 and got[("task", "3")] == 3
    err = got[("task", "two")]
    assert isinstance(err, ValueError) and "two" in str(err)


def test_a_failed_fit_on_ray_is_named_and_the_sweep_writes_what_finished(local_ray, cache, tmp_path):
    # 10 labels fit; 5000 labels are more than the tiny pool's training pairs, so that fit fails.
    with pytest.raises(RuntimeError, match=r"1 of 2 fits failed .*pebble at 5000 labels, seed 0"):
        run_benchmark(ENV, [10, 5000], ["pebble"], [0], tmp_path / "out", QUICK, cache_dir=cache,
                      show_progress=False, runner=RayRunner())  # fmt: skip
    rows = _table(tmp_path / "out" / "results.csv")
    assert [(r["method"], r["labels"]) for r in rows] == [("pebble", "10")]


def test_bench_loop_on_ray_gives_the_local_pools_metrics(local_ray, tmp_path):
    outs = {}
    for name, extra in (("local", ["--jobs", "2"]), ("ray", ["--ray"])):
        res = CliRunner().invoke(cli, ["bench", "loop", "--env", "cartpole_swingup", "--method", "pebble,strapper",
                                       "--steps", "1000", "--budget", "20", "--seeds", "0",
                                       "--out", str(tmp_path / name), *extra, *TINY_LOOP])  # fmt: skip
        assert res.exit_code == 0, res.output
        outs[name] = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in outs["ray"] if r["event"] == "episode"]
    assert {(r["method"], r["seed"]) for r in episodes} == {("pebble", 0), ("strapper", 0)}
    assert outs["ray"] == outs["local"]
