"""app/bench_prefetch.py: the annotator's waits come from real render workers and the app's queue."""

from __future__ import annotations

import pytest

from app.bench.prefetch import annotate_session
from app.bench.render import make_segments


@pytest.mark.slow
def test_an_annotator_faster_than_rendering_waits_and_every_pair_gets_labeled(tmp_path):
    segs = make_segments("cartpole_swingup", 2 * (1 + 4))  # one warm-up pair, then 4 pairs
    r = annotate_session("cartpole_swingup", segs, tmp_path, workers=1, interval_s=0.0)
    assert r["pairs"] == 4 and r["workers"] == 1
    # No time to render ahead: the first pair is a cold render and a later one waits for its clips too.
    assert r["first_pair_wait_s"] > 0.02 and r["later_wait_max_s"] > 0.02
    assert r["later_wait_max_s"] >= r["later_wait_median_s"] >= 0
    assert len(list((tmp_path / "media").glob("*.mp4"))) == 2 * 5  # warm-up pair included
    from sqlalchemy import create_engine, text

    engine = create_engine(f"sqlite:///{tmp_path / 'prefetch.sqlite'}")
    with engine.connect() as c:
        assert c.execute(text("select count(*) from labels")).scalar_one() == 4
    engine.dispose()
