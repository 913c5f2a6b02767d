"""Which pair an annotator gets next: qualification gold first, then the queue with a little gold mixed in.

Per run (``app.store.gold``): while an annotator is qualifying there, only gold pairs of that run; once
passed, the run's queue, with a keyed draw at ``Run.gold_rate`` handing a gold pair instead; after failing,
nothing of that run, and while my last qualification answers are still inside their undo window
(``pending``), nothing of it yet. An excluded annotator gets nothing. Everything else is ``queries.claim_next``.
"""

from __future__ import annotations

import hashlib
import hmac
from datetime import datetime, timedelta

from sqlalchemy import exists, func, or_, select
from sqlmodel import Session

from app.store import gold, queries
from app.store.models import Annotator, Label, Pair, Run


def _draw(seed: str, annotator_id: int, n: int) -> float:
    """A uniform number in [0, 1) fixed by (annotator, how many answers so far), unpredictable to them."""
    digest = hmac.new(seed.encode(), f"gold:{annotator_id}:{n}".encode(), hashlib.sha256).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def _runs_with_work(session: Session, now: datetime) -> list[Run]:
    """Running runs that have ready pairs someone could be given, or gold pairs, oldest first (a stopped
    run serves nothing: its learner is not there to use the answers)."""
    has_work = exists().where(  # EXISTS stops at the first such pair of each run (few runs, many pairs)
        Pair.run_id == Run.id,
        Pair.render_status == "ready",
        or_(Pair.labels_count < Pair.labels_wanted, Pair.gold_answer.is_not(None)),
    )
    return list(session.exec(select(Run).where(Run.status == "running", has_work)
                             .order_by(Run.created_at, Run.id)).scalars())  # fmt: skip


def next_pair(
    session: Session,
    annotator_id: int,
    now: datetime,
    lease_s: int,
    exclude: tuple[str, ...] = (),
    seed: str = "",
    undo_s: float = 0,
) -> Pair | None:
    """Reserve (or hand out, for gold) the next pair for ``annotator_id``; None when there is none for me.
    Gold answers younger than ``undo_s`` do not count toward qualification yet (``gold.qualification``)."""
    me = session.get(Annotator, annotator_id)
    if me is None or me.excluded:
        return None
    live = gold.live_serve(session, annotator_id, now, exclude)
    if live is not None:
        return live
    allowed: list[str] = []
    answered = None
    settled = now - timedelta(seconds=undo_s) if undo_s > 0 else None
    for run in _runs_with_work(session, now):
        q = gold.qualification(session, annotator_id, run, settled)
        # off: too few gold pairs to qualify anyone; provisional: none left for me, as of now
        provisional = q.status in ("off", "provisional")
        if provisional and gold.scan_due(run, now) and (had := gold.gold_count(session, run.id)) < q.first:
            if gold.ensure_gold(session, run, q.first, now, annotator_id) > had:  # new pairs made gold
                q = gold.qualification(session, annotator_id, run, settled)
                provisional = q.status in ("off", "provisional")
        if q.status == "qualifying":
            pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed)
            if pair is not None:
                return pair
            continue  # my gold pairs are with me already (the page preloads): the queue waits
        if q.status in ("failed", "pending"):
            continue
        if run.gold_rate > 0 and not provisional:  # provisional: nothing to draw until a new scan
            if answered is None:
                answered = session.exec(
                    select(func.count()).select_from(Label).where(Label.annotator_id == annotator_id)
                ).scalar_one()
            if _draw(seed, annotator_id, answered + len(exclude)) < run.gold_rate:
                pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed)
                if pair is None:  # I have seen every gold pair: promote one more clear pair, if any
                    gold.ensure_gold(session, run, gold.gold_count(session, run.id) + 1, now, annotator_id)
                    pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed)
                if pair is not None:
                    return pair
        allowed.append(run.id)
    if not allowed:
        return None
    return queries.claim_next(session, annotator_id, now, lease_s, exclude, runs=tuple(allowed))
