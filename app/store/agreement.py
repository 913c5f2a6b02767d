"""Inter-annotator agreement and agreement with the oracle, computed from label rows.

Pure functions over ``(pair_id, who, source, choice[, swapped, response_ms])`` tuples; ``skip`` answers
carry no preference and are left out of agreement (they count in each person's skip rate). Each person's
pace (median response time), skip rate and left-press rate (how often they pressed the clip shown on the
left, among left/right answers: sides are shown in random order, so 0.5 means no position bias) come
from the same rows. The chance-corrected score is Fleiss-style: ``(P_o - P_e) / (1 - P_e)`` with ``P_o`` the
share of agreeing annotator pairs on the same segment pair and ``P_e`` from the overall choice shares.
"""

from __future__ import annotations

import statistics
from collections import Counter, defaultdict
from collections.abc import Iterable
from itertools import combinations

from sqlalchemy import func, select
from sqlmodel import Session

from app.store.models import Annotator, Label, Pair

PREFERENCES = ("left", "right", "equal")


def agreement(rows: Iterable[tuple]) -> dict:
    """Summary for the dashboard: overall pairwise agreement, kappa, and per-annotator rates."""
    humans: dict[str, dict[str, str]] = defaultdict(dict)  # pair -> who -> choice
    oracle: dict[str, str] = {}
    habits: dict[str, Counter] = defaultdict(Counter)
    times: dict[str, list[int]] = defaultdict(list)
    for pair_id, who, source, choice, *extra in rows:
        swapped, response_ms = (extra + [None, None])[:2]
        if source != "oracle":
            habits[who]["answers"] += 1
            habits[who]["skips"] += choice == "skip"
            if choice in ("left", "right") and swapped is not None:
                habits[who]["sided"] += 1
                habits[who]["pressed_left"] += (choice == "left") != bool(swapped)
            if response_ms is not None:
                times[who].append(response_ms)
        if choice not in PREFERENCES:
            continue
        if source == "oracle":
            oracle[pair_id] = choice
        else:
            humans[pair_id][who] = choice
    agree = total = 0
    shares: Counter[str] = Counter()
    per: dict[str, Counter] = defaultdict(Counter)
    for pair_id, answers in humans.items():
        shares.update(answers.values())
        for who, choice in answers.items():
            per[who]["labels"] += 1
            if pair_id in oracle:
                per[who]["oracle_n"] += 1
                per[who]["oracle_agree"] += choice == oracle[pair_id]
        for (a, ca), (b, cb) in combinations(sorted(answers.items()), 2):
            same = ca == cb
            total += 1
            agree += same
            for who in (a, b):
                per[who]["peer_n"] += 1
                per[who]["peer_agree"] += same
    n = sum(shares.values())
    p_o = agree / total if total else None
    p_e = sum((c / n) ** 2 for c in shares.values()) if n else None
    kappa = None
    if p_o is not None and p_e is not None and p_e < 1:
        kappa = (p_o - p_e) / (1 - p_e)
    return {
        "pairs_with_several_labels": sum(1 for a in humans.values() if len(a) >= 2),
        "annotator_pairs": total,
        "pairwise_agreement": p_o,
        "kappa": kappa,
        "annotators": [
            {
                "annotator": who,
                "labels": per[who]["labels"],
                "peer_agreement": per[who]["peer_agree"] / per[who]["peer_n"] if per[who]["peer_n"] else None,
                "oracle_agreement": per[who]["oracle_agree"] / per[who]["oracle_n"] if per[who]["oracle_n"] else None,
                "oracle_checked": per[who]["oracle_n"],
                "skip_rate": h["skips"] / h["answers"] if h["answers"] else None,
                "left_rate": h["pressed_left"] / h["sided"] if h["sided"] else None,
                "median_response_ms": statistics.median(times[who]) if times[who] else None,
            }
            for who, h in sorted(habits.items())
        ],
    }


def label_rows(s: Session, run_id: str | None = None) -> list[tuple]:
    """``(pair_id, who, source, choice, swapped, response_ms)`` of every label on an ordinary pair (of one
    run, if given)."""
    stmt = select(Label.pair_id, Annotator.name, Label.source, Label.choice, Label.swapped,
                  Label.response_ms).outerjoin(Annotator, Annotator.id == Label.annotator_id)  # fmt: skip
    # Gold pairs measure people against a known answer (app.store.gold), not against each other.
    stmt = stmt.join(Pair, Pair.id == Label.pair_id).where(Pair.gold_answer.is_(None))
    if run_id:
        stmt = stmt.where(Pair.run_id == run_id)
    return [(p, name or "oracle", src, ch, sw, ms) for p, name, src, ch, sw, ms in s.exec(stmt)]


def answers_per_annotator(s: Session, run_id: str | None = None) -> dict[str, int]:
    """Name -> every answer the person gave (of one run, if given): gold pairs, skips and set-aside labels
    included, as the page's "Today", the export and the dashboard all count them (one definition)."""
    stmt = (select(Annotator.name, func.count(Label.id)).join(Label, Label.annotator_id == Annotator.id)
            .join(Pair, Pair.id == Label.pair_id).group_by(Annotator.name))  # fmt: skip
    if run_id:
        stmt = stmt.where(Pair.run_id == run_id)
    return dict(s.exec(stmt).all())
