"""The review of a run's labels for researchers: one row per answer with the model's newest belief, sorted
and filtered in SQL, a page at a time.

Disagreement is ``|P − y|``: the newest fit's ensemble-mean P[left ≻ right] against the answer's y (left 1,
right 0, equal 0.5; both in the learner's order, so it is the same number in the order the person saw).
Spread is the std of P across the ensemble's members. Skips and pairs no fit has seen yet have neither;
they sort last either way. Rows are answers on the run's ordinary pairs (answers on gold copies only
measure annotators); a pair with a gold copy is "gold" and carries its known answer. ``oracle_pair``: the pair
was asked of the oracle teacher (its oracle answer can be excluded; a mixed run's oracle audit cannot).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import and_, case, func, literal, select
from sqlalchemy.orm import aliased
from sqlmodel import Session

from app.config import iso_z
from app.store.beliefs import latest_fit
from app.store.models import Annotator, Label, Pair, PairBelief
from app.store.queries import SWAP_CHOICE

#: Sort keys a researcher may ask for.
SORTS = ("disagreement", "spread", "p_left", "annotator", "created")
GOLD_FILTERS = ("any", "yes", "no")
MAX_PER_PAGE = 200

_GOLD = aliased(Pair, name="gold_copy")
_Y = case((Label.choice == "left", 1.0), (Label.choice == "right", 0.0), (Label.choice == "equal", 0.5),
          else_=None)  # fmt: skip
_WHO = func.coalesce(Annotator.name, literal("oracle"))


@dataclass(frozen=True)
class ReviewQuery:
    """One page of the review: the run, the sort, the filters (``annotator``: a name, or "oracle")."""

    run_id: str
    sort: str = "disagreement"
    descending: bool = True
    annotator: str | None = None
    gold: str = "any"
    page: int = 1
    per_page: int = 50

    def __post_init__(self) -> None:
        if self.sort not in SORTS:
            raise ValueError(f"sort must be one of {', '.join(SORTS)}")
        if self.gold not in GOLD_FILTERS:
            raise ValueError(f"gold must be one of {', '.join(GOLD_FILTERS)}")
        if not 1 <= self.per_page <= MAX_PER_PAGE or self.page < 1:
            raise ValueError(f"page must be ≥ 1 and per_page 1 to {MAX_PER_PAGE}")


def _filtered(q, rq: ReviewQuery, fit: int | None, count: bool = False):
    """``q`` joined to the pair, its person, its newest belief and its gold copy, and filtered; a ``count``
    joins only what the filters need. Pairs are reached through ``ix_pairs_run_gold_id`` alone: their rows
    (a payload between the first columns and the last) are never read for 10,000 answers."""
    q = q.select_from(Label).join(Pair, Pair.id == Label.pair_id)
    if not count or (rq.annotator and rq.annotator != "oracle"):
        q = q.outerjoin(Annotator, Annotator.id == Label.annotator_id)
    if not count:
        q = q.outerjoin(PairBelief, and_(PairBelief.pair_id == Label.pair_id, PairBelief.fit == (fit or 0)))
    if not count or rq.gold != "any":
        q = q.outerjoin(_GOLD, _GOLD.gold_of == Pair.id)
    q = q.where(Pair.run_id == rq.run_id, Pair.gold_answer.is_(None))
    if rq.annotator == "oracle":
        q = q.where(Label.annotator_id.is_(None))
    elif rq.annotator:
        q = q.where(Annotator.name == rq.annotator)
    if rq.gold != "any":
        q = q.where(_GOLD.id.is_not(None) if rq.gold == "yes" else _GOLD.id.is_(None))
    return q


def review(s: Session, rq: ReviewQuery) -> dict:
    """``{"rows": [...], "total", "page", "per_page", "fit"}``: one page of answers, sorted in SQL."""
    fit = latest_fit(s, rq.run_id)
    disagreement = func.abs(PairBelief.p_left - _Y)
    key = {"disagreement": disagreement, "spread": PairBelief.p_std, "p_left": PairBelief.p_left,
           "annotator": _WHO, "created": Label.created_at}[rq.sort]  # fmt: skip
    order = key.desc() if rq.descending else key.asc()
    q = _filtered(select(
        Label.id, Label.pair_id, Label.choice, Label.swapped, Label.excluded, Label.source, Label.created_at,
        Label.response_ms, _WHO, PairBelief.p_left, PairBelief.p_std, disagreement, _GOLD.gold_answer,
    ), rq, fit)  # fmt: skip
    q = q.order_by(order.nulls_last(), Label.id).offset((rq.page - 1) * rq.per_page).limit(rq.per_page)
    total = s.exec(_filtered(select(func.count()), rq, fit, count=True)).scalar_one()
    found = s.exec(q).all()
    shown = s.exec(select(Pair.id, Pair.render_status, Pair.meta).where(Pair.id.in_({r[1] for r in found}))).all()
    ready = {pid for pid, status, _ in shown if status == "ready"}
    oracle = {pid for pid, _, meta in shown if (meta or {}).get("teacher") == "oracle"}  # an oracle run's pairs
    rows = []
    for lid, pid, choice, swapped, excluded, source, at, ms, who, p, spread, dis, gold in found:
        rows.append({
            "label_id": lid, "pair_id": pid, "annotator": who, "source": source, "choice": choice,
            "swapped": bool(swapped), "pressed": SWAP_CHOICE[choice] if swapped else choice,
            "p_left": _r(p), "p_shown_left": _r(None if p is None else (1.0 - p if swapped else p)),
            "p_std": _r(spread), "disagreement": _r(dis), "gold_answer": gold, "excluded": bool(excluded),
            "created_at": iso_z(at), "response_ms": ms, "ready": pid in ready, "oracle_pair": pid in oracle,
        })  # fmt: skip
    return {"rows": rows, "total": total, "page": rq.page, "per_page": rq.per_page, "fit": fit}


def annotators_of(s: Session, run_id: str) -> list[str]:
    """Who answered the run's ordinary pairs ("oracle" for the scripted teacher), for the page's filter."""
    q = (select(_WHO).select_from(Label).join(Pair, Pair.id == Label.pair_id)
         .outerjoin(Annotator, Annotator.id == Label.annotator_id)
         .where(Pair.run_id == run_id, Pair.gold_answer.is_(None)).distinct())  # fmt: skip
    return sorted(s.exec(q).scalars())


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)
