"""Load check (a benchmark, not a test): N simulated annotators on loopback for S seconds.

``python -m app.bench.labels --annotators 20 --seconds 60 --out DIR`` starts the app under waitress on a
temp SQLite file, lets each simulated annotator loop next-pair → label, and writes ``DIR/labels_load.json``
with p50/p95 latency of both calls and whether any label was lost (201 without a row) or doubled.
Saturating by default (each annotator asks again at once); ``--pace S`` has each one answer every S
seconds (starts spread over the first S), the load of real people.
"""

from __future__ import annotations

import argparse
import http.cookiejar
import json
import re
import statistics
import tempfile
import threading
import time
import urllib.error
import urllib.request
from datetime import datetime, timedelta, timezone
from pathlib import Path

from sqlalchemy import func, select
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Label, Pair, Run
from app.store.payload import encode_payload
from app.store.users import create_user


def _seed(engine, n_pairs: int, gold: bool = False) -> None:
    """``n_pairs`` ready pairs of one run. With ``gold``, every third pair is clearly one-sided (automatic
    gold) and the run qualifies on 5 gold pairs with a pass mark of 0 (these annotators answer blindly)."""
    import numpy as np

    arrays = {
        f"{s}_{k}": np.zeros(shape, np.float32)
        for s in ("left", "right")
        for k, shape in (
            ("obs", (50, 24)),
            ("actions", (50, 6)),
            ("true_rewards", (50,)),
            ("states", (50, 1)),
        )
    }
    blob, now = encode_payload(arrays), datetime.now(timezone.utc)
    with Session(engine) as s:
        s.add(Run(id="load", env="walker_walk", method="pebble", status="running", budget=n_pairs,
                  gold_first=5 if gold else 0, gold_pass=0, gold_rate=0.05))  # fmt: skip
        s.flush()
        for i in range(n_pairs):
            s.add(
                Pair(
                    id=f"load-{i:06d}",
                    run_id="load",
                    env="walker_walk",
                    segment_length=50,
                    payload=blob,
                    render_status="ready",
                    meta={"return_left": 10.0 if gold and i % 3 == 0 else 0.0, "return_right": 0.0},
                    left_clip="a.mp4",
                    right_clip="b.mp4",
                    created_at=now + timedelta(microseconds=i),
                )
            )
        s.commit()


def _annotator(base: str, name: str, password: str, until: float, out: dict, pace: float = 0.0,
               offset: float = 0.0) -> None:  # fmt: skip
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))
    token = re.search(
        r'name="csrf_token" value="([^"]+)"', opener.open(base + "/login").read().decode()
    ).group(1)
    opener.open(
        urllib.request.Request(
            base + "/login", data=f"username={name}&password={password}&csrf_token={token}".encode()
        )
    )
    token = re.search(r'name="csrf-token" content="([^"]+)"', opener.open(base + "/").read().decode()).group(
        1
    )
    due = time.time() + offset
    while time.time() < until:
        if pace:
            time.sleep(max(0.0, due - time.time()))
            due += pace
        t0 = time.perf_counter()
        resp = opener.open(base + "/api/pairs/next")
        out["next"].append(time.perf_counter() - t0)
        if resp.status == 204:
            break
        pid = json.load(resp)["pair_id"]
        req = urllib.request.Request(
            base + f"/api/pairs/{pid}/label",
            data=b'{"choice":"left"}',
            method="POST",
            headers={"Content-Type": "application/json", "X-CSRFToken": token},
        )
        t0 = time.perf_counter()
        try:
            code = opener.open(req).status
        except urllib.error.HTTPError as exc:
            code = exc.code
        out["label"].append(time.perf_counter() - t0)
        out["codes"].append(code)


def run(annotators: int, seconds: float, out_dir: Path, pace: float = 0.0, gold: bool = False) -> dict:
    """Run the load check and return (and write) its summary (``pace`` > 0: one label per ``pace`` s each;
    ``gold``: with qualification and gold pairs, see ``_seed``)."""
    from waitress import create_server

    inst = Path(tempfile.mkdtemp(prefix="preflab-load-"))
    app = create_app(Settings(instance_path=inst, secret_key="load"))
    engine = app.extensions["preflab.engine"]
    _seed(engine, 200_000 if seconds > 30 and not pace else 50_000, gold)
    passwords = {f"a{i}": db.transact(engine, create_user, f"a{i}", "annotator") for i in range(annotators)}
    srv = create_server(app, host="127.0.0.1", port=0, threads=8)
    threading.Thread(target=srv.run, daemon=True).start()
    base = f"http://127.0.0.1:{srv.effective_port}"
    out: dict[str, list] = {"next": [], "label": [], "codes": []}
    until = time.time() + seconds
    threads = [
        threading.Thread(target=_annotator, args=(base, n, p, until, out, pace, pace * i / annotators))
        for i, (n, p) in enumerate(passwords.items())
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    srv.close()
    with Session(engine) as s:
        rows = s.exec(select(func.count()).select_from(Label)).scalar_one()
        doubled = s.exec(  # gold pairs are answered by everyone: only ordinary pairs can be doubled
            select(func.count()).select_from(
                select(Label.pair_id).join(Pair, Pair.id == Label.pair_id).where(Pair.gold_answer.is_(None))
                .group_by(Label.pair_id).having(func.count() > 1).subquery()
            )
        ).scalar_one()
        gold_answers = s.exec(
            select(func.count()).select_from(Label).join(Pair, Pair.id == Label.pair_id)
            .where(Pair.gold_answer.is_not(None))
        ).scalar_one()  # fmt: skip

    def pct(xs, q):
        return round(statistics.quantiles(xs, n=100)[q - 1] * 1000, 2) if len(xs) > 1 else None

    summary = {
        "annotators": annotators,
        "seconds": seconds,
        "pace_s": pace,
        "labels_201": out["codes"].count(201),
        "label_rows": rows,
        "non_201": sorted(set(c for c in out["codes"] if c != 201)),
        "pairs_labeled_twice": doubled,
        "gold": gold,
        "gold_answers": gold_answers,
        "next_ms_p50": pct(out["next"], 50),
        "next_ms_p95": pct(out["next"], 95),
        "label_ms_p50": pct(out["label"], 50),
        "label_ms_p95": pct(out["label"], 95),
        "lost": out["codes"].count(201) - rows,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    name = (f"labels_paced_{pace:g}s" if pace else "labels_load") + ("_gold" if gold else "") + ".json"
    (out_dir / name).write_text(json.dumps(summary, indent=2) + "\n")
    engine.dispose()
    return summary


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--annotators", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    ap.add_argument("--pace", type=float, default=0.0, help="seconds between one annotator's labels (0: saturate)")
    ap.add_argument("--gold", action="store_true", help="qualification and gold pairs on (see _seed)")
    args = ap.parse_args()
    if args.pace < 0 or args.annotators < 1 or args.seconds <= 0:
        ap.error("--pace must be >= 0, --annotators >= 1, --seconds > 0")
    print(json.dumps(run(args.annotators, args.seconds, args.out, args.pace, args.gold), indent=2))
