"""Inter-annotator agreement and agreement with the oracle, computed from label rows.

Pure functions over ``(pair_id, who, source, choice)`` tuples; ``skip`` answers carry no preference and
are left out. The chance-corrected score is Fleiss-style: ``(P_o - P_e) / (1 - P_e)`` with ``P_o`` the
share of agreeing annotator pairs on the same segment pair and ``P_e`` from the overall choice shares.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable
from itertools import combinations

from sqlalchemy import select
from sqlmodel import Session

from app.store.models import Annotator, Label, Pair

PREFERENCES = ("left", "right", "equal")


def agreement(rows: Iterable[tuple[str, str, str, str]]) -> dict:
    """Summary for the dashboard: overall pairwise agreement, kappa, and per-annotator rates."""
    humans: dict[str, dict[str, str]] = defaultdict(dict)  # pair -> who -> choice
    oracle: dict[str, str] = {}
    for pair_id, who, source, choice in rows:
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
                "labels": c["labels"],
                "peer_agreement": c["peer_agree"] / c["peer_n"] if c["peer_n"] else None,
                "oracle_agreement": c["oracle_agree"] / c["oracle_n"] if c["oracle_n"] else None,
                "oracle_checked": c["oracle_n"],
            }
            for who, c in sorted(per.items())
        ],
    }


def label_rows(s: Session, run_id: str | None = None) -> list[tuple[str, str, str, str]]:
    """``(pair_id, who, source, choice)`` of every label (of one run, if given)."""
    stmt = select(Label.pair_id, Annotator.name, Label.source, Label.choice).outerjoin(
        Annotator, Annotator.id == Label.annotator_id
    )
    if run_id:
        stmt = stmt.join(Pair, Pair.id == Label.pair_id).where(Pair.run_id == run_id)
    return [(p, name or "oracle", src, ch) for p, name, src, ch in s.exec(stmt)]
