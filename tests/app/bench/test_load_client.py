"""The label load benchmark's clients (app/bench/load_client.py) against the real app: waitress in the
benchmark's process, and ``preflab serve``'s own web process (gunicorn)."""

import pytest

from app.bench.labels import run

pytestmark = pytest.mark.slow  # seeds 50,000 pairs and serves them for a few seconds


@pytest.mark.parametrize("keep_alive", [False, True])
def test_both_clients_label_through_the_real_server_and_lose_nothing(tmp_path, keep_alive):
    out = run(annotators=3, seconds=2, out_dir=tmp_path, client_procs=1, keep_alive=keep_alive)
    assert out["labels_201"] > 10 and out["non_201"] == []
    assert out["label_rows"] == out["labels_201"] and out["lost"] == 0 and out["pairs_labeled_twice"] == 0
    assert out["client_connections"] == ("one persistent per annotator" if keep_alive else "one per request")
    assert (tmp_path / ("labels_load_keepalive.json" if keep_alive else "labels_load.json")).exists()


def test_the_benchmark_drives_what_preflab_serve_runs(tmp_path):
    """``--server gunicorn`` (the command line's default): ``preflab serve --role web`` in its own process
    on the temp SQLite file; its web CPU is counted over its descendants (the gunicorn worker)."""
    out = run(annotators=3, seconds=2, out_dir=tmp_path, client_procs=1, server="gunicorn")
    assert out["server"] == "preflab serve --role web --workers 1 --server gunicorn"
    assert out["labels_201"] > 10 and out["lost"] == 0 and out["pairs_labeled_twice"] == 0
    assert out["cpu_s"]["web"] > 0 and (tmp_path / "labels_load_sqlite_w1.json").exists()
