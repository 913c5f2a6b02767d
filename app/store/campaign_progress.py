"""A campaign's progress and quality, for the dashboard's campaign panel: pairs with labels and left, pace,
an ETA, per-pair agreement and κ, and per annotator their gold accuracy and position bias.

Counts are over the campaign's ordinary pairs (gold copies measure people, they are not the dataset);
agreement and κ come from ``app.store.agreement``, gold from ``app.store.gold``, the votes per pair from the
same rows as the export's ``aggregate`` (``app.store.aggregate``).
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from datetime import datetime, timedelta

from sqlalchemy import case, func, select
from sqlmodel import Session

from app.store import agreement, gold
from app.store.aggregate import aggregate
from app.store.models import Label, Pair, Run

#: The pace is measured over the last hour of labels (or since the first label, if that is sooner).
PACE_WINDOW = timedelta(hours=1)
MIN_WINDOW_S = 60.0  # a pace from the first few seconds would promise an absurd ETA


def _counts(s: Session, run_id: str) -> dict:
    open_ = Pair.labels_count < Pair.labels_wanted
    total, labeled, with_k, wanted = s.exec(
        select(func.count(), func.sum(case((Pair.labels_count > 0, 1), else_=0)),
               func.sum(case((open_, 0), else_=1)),
               func.sum(case((open_, Pair.labels_wanted - Pair.labels_count), else_=0)))
        .where(Pair.run_id == run_id, Pair.gold_answer.is_(None))
    ).one()  # fmt: skip
    ready = s.exec(select(func.count()).where(Pair.run_id == run_id, Pair.gold_answer.is_(None), open_,
                                              Pair.render_status == "ready")).scalar_one()  # fmt: skip
    return {"pairs": total, "labeled": labeled or 0, "with_k": with_k or 0, "left": total - (with_k or 0),
            "labels_left": wanted or 0, "ready": ready}  # fmt: skip


def _pace(s: Session, run_id: str, now: datetime, labels_left: int) -> dict:
    since = now - PACE_WINDOW
    mine = (Label.source == "human", Pair.run_id == run_id)
    recent, first = s.exec(select(func.count(), func.min(Label.created_at)).join(Pair, Pair.id == Label.pair_id)
                           .where(*mine, Label.created_at >= since)).one()  # fmt: skip
    if not recent:
        return {"labels_last_hour": 0, "labels_per_hour": None, "eta_s": None}
    window_s = max((now - gold.aware(first)).total_seconds(), MIN_WINDOW_S)
    per_hour = recent * 3600.0 / window_s
    return {"labels_last_hour": recent, "labels_per_hour": round(per_hour, 1),
            "eta_s": round(labels_left / per_hour * 3600.0) if labels_left else 0}  # fmt: skip


def _per_pair(rows: list[tuple]) -> dict:
    votes: dict[str, Counter] = defaultdict(Counter)
    for pair_id, _who, source, choice, *_ in rows:
        if source == "human":
            votes[pair_id][choice] += 1
    shares = [a["agreement"] for a in map(aggregate, votes.values())
              if a["agreement"] is not None and sum(a["votes"][c] for c in agreement.PREFERENCES) >= 2]  # fmt: skip
    return {"pairs_with_2_votes": len(shares), "unanimous": sum(1 for x in shares if x == 1.0),
            "mean_agreement": round(sum(shares) / len(shares), 4) if shares else None}  # fmt: skip


def campaign_progress(s: Session, run: Run, now: datetime, settled_before: datetime | None = None) -> dict:
    """The panel's numbers for ``run`` at ``now``; gold answers count once settled (as the queue counts them)."""
    counts = _counts(s, run.id)
    rows = agreement.label_rows(s, run.id)
    summary = agreement.agreement(rows)
    bias = {r["annotator"]: r for r in summary["annotators"]}
    answers = agreement.answers_per_annotator(s, run.id)
    people = []
    for name, g in sorted(gold.annotator_gold(s, run, settled_before).items()):
        if name not in answers and not g["gold_answered"]:
            continue  # never labeled this campaign
        people.append({"annotator": name, "labels": answers.get(name, 0), "gold_right": g["gold_right"],
                       "gold_answered": g["gold_answered"], "gold_accuracy": g["gold_accuracy"],
                       "left_rate": (bias.get(name) or {}).get("left_rate"), "excluded": g["excluded"],
                       "qualification": g.get("qualification")})  # fmt: skip
    k = json.loads(run.config_json or "{}").get("labels_wanted")  # what `campaign new --k` asked
    return {"run_id": run.id, "k": k, "importing": run.importing_until is not None, **counts,
            **_pace(s, run.id, now, counts["labels_left"]), **_per_pair(rows), "kappa": summary["kappa"],
            "pairwise_agreement": summary["pairwise_agreement"], "annotators": people}  # fmt: skip
