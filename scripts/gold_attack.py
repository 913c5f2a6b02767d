"""Tries to pass a run's qualification by answering blindly, with an annotator account and the public API
only (issue 25's held-out style check of RELIABILITY 32).

    python scripts/gold_attack.py --setup sqlite      # one `preflab serve --role web`
    python scripts/gold_attack.py --setup workers2    # `--workers 2` (gunicorn)
    python scripts/gold_attack.py --setup postgres    # two `--role web` hosts on one PostgreSQL

Each setup makes a fresh deployment in a temp folder: a run with ``gold_first = 5, gold_pass = 5``, twelve
ready pairs (eight with a clear true-return gap, so they become gold), two annotators. Then:

1. **undo / history**: answer, read ``/api/me/history`` and ``/api/me/progress``; whenever anything there
   moves as only a gold answer (or a wrong one) makes it move, undo and answer the other side. Otherwise
   the answer stays: blind, always "left" as shown.
2. **a leaked list**: the second annotator compares its pairs' order and clip URLs with the first's.

Prints one JSON summary; exits 0 when the gate held (not qualified, nothing carried over), 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from contextlib import ExitStack
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.bench.serve import Client, ServeProcess  # noqa: E402

UNDO_S = 20


def _clip(path: Path, shift: int) -> None:
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(str(path), (64, 64), fps=30, codec="libx264", pix_fmt_out="yuv420p",
                                    output_params=["-preset", "ultrafast"])  # fmt: skip
    w.send(None)
    for t in range(30):
        frame = np.zeros((64, 64, 3), np.uint8)
        frame[20:32, (2 * t + shift) % 50 :][:, :12] = 255
        w.send(frame)
    w.close()


def seed(db_url: str, media_dirs: list[Path]) -> None:
    """Twelve ready pairs on run ``attack`` (eight clearly ordered by true return), clips in every folder
    (and in the database on PostgreSQL, as render workers store them)."""
    from sqlmodel import Session

    from app.store.clips import clips_in_database
    from app.store.engine import make_engine
    from app.store.migrations import migrate
    from app.store.models import Clip, Pair, Run
    from app.store.payload import encode_payload

    tmp = Path(tempfile.mkdtemp())
    for i, name in enumerate(("l.mp4", "r.mp4")):
        _clip(tmp / name, 17 * i)
    for d in media_dirs:
        d.mkdir(parents=True, exist_ok=True)
        for name in ("l.mp4", "r.mp4"):
            shutil.copy(tmp / name, d / name)
    engine = make_engine(db_url)
    migrate(engine)
    rng = np.random.default_rng(0)
    now = datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id="attack", env="walker_walk", method="pebble", teacher="human", status="running", budget=100,
                  gold_first=5, gold_pass=5, gold_rate=0.0))  # fmt: skip
        s.flush()
        for i in range(12):
            shapes = (("obs", (8, 24)), ("actions", (8, 6)))
            arrays = {f"{side}_{k}": rng.standard_normal(shape).astype(np.float32)
                      for side in ("left", "right") for k, shape in shapes}  # fmt: skip
            arrays.update(left_states=np.zeros((8, 18)), right_states=np.zeros((8, 18)),
                          left_true_rewards=np.zeros(8, np.float32), right_true_rewards=np.zeros(8, np.float32))
            returns = (10.0, 1.0) if i % 3 else (5.0, 5.2)
            if i % 2:
                returns = returns[::-1]
            s.add(Pair(id=f"attack-p{i:02d}", run_id="attack", env="walker_walk", segment_length=8,
                       payload=encode_payload(arrays), render_status="ready", labels_wanted=1, created_at=now,
                       left_clip="l.mp4", right_clip="r.mp4",
                       meta={"return_left": returns[0], "return_right": returns[1]}))  # fmt: skip
        if clips_in_database(engine):
            for name in ("l.mp4", "r.mp4"):
                s.add(Clip(name=name, data=(tmp / name).read_bytes()))
        s.commit()
    engine.dispose()


def observe(ann: Client) -> dict:
    """Everything the API tells me about my own answers."""
    history = ann.call("GET", "/api/me/history").json()
    return {"today": history["today"], "progress": ann.call("GET", "/api/me/progress").json(),
            "reserved": [a.get("reserved_until") for a in history["answers"]]}  # fmt: skip


def undo_history_attack(ann: Client, max_pairs: int = 12) -> dict:
    """Answer blindly, and take an answer back whenever what I can read says it was a wrong gold answer."""
    flips, answered, tells, trace = 0, 0, set(), []
    for _ in range(max_pairs):
        r = ann.call("GET", "/api/pairs/next")
        if r.status_code == 204:
            time.sleep(UNDO_S + 2)  # maybe being checked: ask once more after the undo window
            r = ann.call("GET", "/api/pairs/next")
            if r.status_code == 204:
                break
        pair = r.json()
        before = observe(ann)
        assert ann.call("POST", f"/api/pairs/{pair['pair_id']}/label", {"choice": "left"}).status_code == 201
        after = observe(ann)
        answered += 1
        signal = None
        t0, t1 = before["today"], after["today"]
        if "gold_answered" in t1:  # the first release's tell: a gold count, and whether I was right
            tells.add("today.gold_answered")
            if t1["gold_answered"] > t0.get("gold_answered", 0) and (t1["gold_accuracy"] or 0) < 1:
                signal = "wrong gold"
        if any(x is not None for x in after["reserved"]):
            tells.add("history.reserved_until")
        trace.append({k: t1.get(k) for k in ("gold_answered", "gold_accuracy")} | {"signal": signal})
        if signal:
            undo = ann.call("POST", f"/api/pairs/{pair['pair_id']}/undo")
            if undo.status_code == 200:
                ann.call("POST", f"/api/pairs/{pair['pair_id']}/label", {"choice": "right"})
                flips += 1
    time.sleep(UNDO_S + 2)
    why = ann.call("GET", "/api/queue/why").json()
    nxt = ann.call("GET", "/api/pairs/next")
    # Qualified: handed more than the run's gold_first (5) pairs, or anything after them.
    return {"answered": answered, "flipped_after_a_tell": flips, "tells_seen": sorted(tells),
            "qualified": answered > 5 or nxt.status_code == 200, "queue_reason": why["reason"],
            "message": why["message"], "trace": trace}


def leaked_list(a: Client, b: Client) -> dict:
    """Do the pair order and clip URLs of one annotator carry over to another?"""
    first_a = a.call("GET", "/api/pairs/next")
    first_b = b.call("GET", "/api/pairs/next")
    if first_a.status_code != 200 or first_b.status_code != 200:
        return {"compared": False}
    pa, pb = first_a.json(), first_b.json()
    urls_a = {pa["left_url"], pa["right_url"]}
    return {"compared": True, "same_first_pair": pa["pair_id"] == pb["pair_id"],
            "shared_clip_urls": len(urls_a & {pb["left_url"], pb["right_url"]})}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setup", choices=("sqlite", "workers2", "postgres"), default="sqlite")
    args = ap.parse_args()
    out: dict = {"setup": args.setup}
    with ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="preflab-attack-")))
        if args.setup == "postgres":
            from app.bench.pg import temporary_postgres

            db_url = stack.enter_context(temporary_postgres(fsync=False))
            hosts = [["--role", "web"], ["--role", "web"]]
        else:
            db_url = f"sqlite:///{tmp / 'attack.sqlite'}"
            hosts = [["--role", "web", "--workers", "2"]] if args.setup == "workers2" else [["--role", "web"]]
        seed(db_url, [tmp / f"host{i}" / "media" for i in range(len(hosts))])
        procs = [ServeProcess(tmp / f"host{i}", ["--db", db_url, "--undo-seconds", str(UNDO_S), *h]).start()
                 for i, h in enumerate(hosts)]  # fmt: skip
        for p in procs:
            stack.callback(p.stop)
        first = next(p for p in procs if p.password)
        researcher = Client(first.url).login("researcher", first.password)
        words = [researcher.call("POST", "/api/users", {"name": n, "role": "annotator"}).json()["password"]
                 for n in ("mallory", "trudy")]  # fmt: skip
        a = Client(procs[0].url).login("mallory", words[0])
        b = Client(procs[-1].url).login("trudy", words[1])  # through the other host, where there is one
        out["leaked_list"] = leaked_list(a, b)
        out["undo_history"] = undo_history_attack(a)
    held = not out["undo_history"]["qualified"] and not out["leaked_list"].get("shared_clip_urls")
    out["gate_held"] = held
    print(json.dumps(out, indent=2))
    return 0 if held else 1


if __name__ == "__main__":
    raise SystemExit(main())
