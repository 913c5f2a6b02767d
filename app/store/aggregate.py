"""The per-pair aggregate the JSONL export writes beside every label: votes, majority and agreement.

Counted are a pair's labels of one source that reach a learner (an excluded annotator's are not); ``skip``
is an answer but no vote. ``majority`` is the most-voted of left / right / equal, None on a tie or with no
vote; ``agreement`` is the share of the votes that chose it (1.0: unanimous, None: no vote).
"""

from __future__ import annotations

from collections import Counter, defaultdict

from sqlalchemy import func, select
from sqlmodel import Session

from app.store.models import Label, Pair

PREFERENCES = ("left", "right", "equal")


def pair_votes(s: Session, run_id: str | None = None, source: str | None = None) -> dict[tuple[str, str], Counter]:
    """``(pair_id, source)`` -> choice counts of the counted labels; one small entry per labeled pair."""
    stmt = (select(Label.pair_id, Label.source, Label.choice, func.count())
            .where(Label.excluded.is_not(True)).group_by(Label.pair_id, Label.source, Label.choice))  # fmt: skip
    if run_id:
        stmt = stmt.join(Pair, Pair.id == Label.pair_id).where(Pair.run_id == run_id)
    if source:
        stmt = stmt.where(Label.source == source)
    out: dict[tuple[str, str], Counter] = defaultdict(Counter)
    for pair_id, src, choice, n in s.exec(stmt):
        out[(pair_id, src)][choice] = n
    return out


def aggregate(votes: Counter) -> dict:
    """The export's ``aggregate`` object of one pair's counts."""
    prefs = {c: int(votes.get(c, 0)) for c in PREFERENCES}
    n = sum(prefs.values())
    top = max(prefs.values())
    winners = [c for c in PREFERENCES if n and prefs[c] == top]
    return {
        "votes": {**prefs, "skip": int(votes.get("skip", 0))},
        "majority": winners[0] if len(winners) == 1 else None,
        "agreement": round(top / n, 4) if n else None,
    }
