"""Peak memory and time of ``preflab import`` (a benchmark): ``python -m app.bench.import_memory --pairs 8000``.

Writes a JSONL file of ``--pairs`` walker pairs (50 steps, oracle labels), imports it with the real CLI
into a fresh SQLite file in a subprocess, and reports the subprocess's peak RSS above that of a
subprocess that only imports the same modules (``ru_maxrss``), as a multiple of the file's size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_PEAK = "import resource; print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
_IMPORTS = "import app.cli, app.store.datasets, app.store.engine, numpy, sqlmodel"


def write_file(path: Path, pairs: int) -> int:
    """``pairs`` lines of ``preflab.pair/1`` (walker sizes); returns the file's size in bytes."""
    row = [[round(0.00123 * (i + j), 5) for i in range(24)] for j in range(50)]
    seg = {"observations": row, "actions": [r[:6] for r in row], "true_rewards": [0.5] * 50}
    with open(path, "w") as f:
        for i in range(pairs):
            f.write(json.dumps({"schema": "preflab.pair/1", "pair_id": f"m-{i}", "run_id": "mem", "env": "walker_walk",
                                "segment_length": 50, "left": seg, "right": seg, "label": "left", "source": "oracle",
                                "annotator": "oracle", "created_at": "2026-12-12T10:00:00Z"}) + "\n")  # fmt: skip
    return path.stat().st_size


def _peak_kb(code: str) -> tuple[int, str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return int(out.stdout.rsplit("maxrss_kb", 1)[1]), out.stdout.splitlines()[0]


def measure(pairs: int, folder: Path) -> dict:
    """Import a generated file of ``pairs`` pairs; peak RSS raised, its ratio to the file, wall time."""
    path, db = folder / f"pairs_{pairs}.jsonl", folder / "import.sqlite"
    size = write_file(path, pairs)
    run = (f"import sys; from app.cli import main; sys.argv = ['preflab', 'import', {str(path)!r}, '--db', "
           f"'sqlite:///{db}']\ntry:\n    main()\nexcept SystemExit:\n    pass\n{_PEAK}")  # fmt: skip
    t0 = time.perf_counter()
    peak, said = _peak_kb(run)
    wall = time.perf_counter() - t0
    floor, _ = _peak_kb(f"{_IMPORTS}; {_PEAK}")
    raised = (peak - floor) * 1024
    return {"pairs": pairs, "file_mb": round(size / 1e6, 1), "peak_rss_mb": round(peak / 1024, 1),
            "raised_mb": round(raised / 1e6, 1), "raised_x_file": round(raised / size, 3), "wall_s": round(wall, 1),
            "cli": said}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="preflab-import-") as tmp:
        print(json.dumps(measure(args.pairs, Path(tmp)), indent=2))


if __name__ == "__main__":
    main()
