"""``preflab bench pseudo-render`` for real on a tiny run: a strapper fit's pseudo-label sample rendered by a real
render worker, then warm beside the session's query pairs (app/bench/pseudo_render.py)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from app.bench.pseudo_render import pseudo_render_command

pytestmark = pytest.mark.slow  # a real fit and ~30 clips rendered twice: ~40 s on two shared cores

TINY = ["reward_updates=20", "reward_update_epochs=0", "reward_hidden_dim=16", "reward_hidden_depth=1",
        "semi_threshold=0.5", "threads=1"]  # fmt: skip


def test_the_sample_is_rendered_by_a_real_worker_and_timed_beside_the_queries(tmp_path):
    args = ["--env", "cartpole_swingup", "--budget", "4", "--out", str(tmp_path)]
    for kv in TINY:
        args += ["--set", kv]
    result = CliRunner().invoke(pseudo_render_command, args)
    assert result.exit_code == 0, result.output
    r = json.loads((tmp_path / "pseudo_render.json").read_text())
    assert 1 <= r["sample_pairs"] <= 20 and r["worker"]["pairs"] == r["sample_pairs"]  # every pair of it rendered
    assert r["worker"]["wall_s"] > 0 and r["worker"]["cpu_s"] > 0 and r["sample_clip_bytes"] > 1000
    assert r["warm_sample"]["pairs"] == r["sample_pairs"] and r["warm_queries"]["pairs"] == 4
    assert r["warm_sample"]["frames_per_clip"] == r["warm_queries"]["frames_per_clip"] == 50
    assert 0 < r["warm_sample"]["median_s"] <= r["warm_sample"]["max_s"]
    assert "its sample of" in result.output and "query pair" in result.output
