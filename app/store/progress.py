"""The annotator's progress line: my answers today and in all, and how many pairs are left for me."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import and_, func, or_, select
from sqlalchemy.orm import aliased
from sqlmodel import Session

from app.store.gold import unanswered_gold
from app.store.models import Annotator, Label, Pair, Run
from app.store.queries import is_free, not_labeled_by


@dataclass(frozen=True)
class Progress:
    """What the progress line shows."""

    done_today: int
    done_total: int
    queue_left: int  # at most QUEUE_LEFT_CAP
    queue_left_more: bool = False  # more than QUEUE_LEFT_CAP are left ("1000+")


#: The progress line counts the pairs left for me up to this many ("1000+" beyond).
QUEUE_LEFT_CAP = 1000


def progress(session: Session, annotator_id: int, now: datetime) -> Progress:
    """My answers today (UTC) and in all, and how many ready pairs I could still be given.

    The count takes one step down for every answer, gold or not, and none for being handed a pair: it
    counts ordinary pairs open to me that have no gold copy, plus gold pairs I have not answered (nor
    labeled the original of), so it never tells a gold pair from another (RELIABILITY 32)."""
    midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
    mine = select(func.count()).select_from(Label).where(Label.annotator_id == annotator_id)
    today = session.exec(mine.where(Label.created_at >= midnight)).scalar_one()
    total = session.exec(mine).scalar_one()
    has_copy = select(_COPIED.gold_of).where(_COPIED.gold_of.is_not(None))
    ordinary = and_(
        Pair.labels_count < Pair.labels_wanted,
        or_(is_free(now), Pair.reserved_by == annotator_id),
        not_labeled_by(annotator_id),
        Pair.id.not_in(has_copy),
    )
    running = select(Run.id).where(Run.status == "running")  # as app.store.assign serves: running runs only
    open_for_me = (
        select(Pair.id)
        .where(Pair.render_status == "ready", Pair.run_id.in_(running), or_(ordinary, unanswered_gold(annotator_id)))
        .limit(QUEUE_LEFT_CAP + 1)  # the per-row checks stop here: a count of 50k pairs took 55 ms
    )
    me = session.get(Annotator, annotator_id)
    if me is None or me.excluded:  # paused by the researcher: nothing is left for me (assign hands out none)
        return Progress(done_today=today, done_total=total, queue_left=0, queue_left_more=False)
    left = session.exec(select(func.count()).select_from(open_for_me.subquery())).scalar_one()
    return Progress(done_today=today, done_total=total, queue_left=min(left, QUEUE_LEFT_CAP),
                    queue_left_more=left > QUEUE_LEFT_CAP)  # fmt: skip


_COPIED = aliased(Pair, name="copied")


