"""An annotator's own recent answers (to look back and change one) and today's summary."""

from __future__ import annotations

import statistics
from datetime import datetime

from sqlalchemy import select
from sqlmodel import Session

from app.store.models import Annotator, Label, Pair
from app.store.queries import SWAP_CHOICE


def recent_answers(s: Session, annotator_id: int, now: datetime, undo_s: int, limit: int = 10) -> list[tuple]:
    """``(label, pair, pressed, can_change)`` for my last ``limit`` answers, newest first. ``pressed`` is
    the side as it was shown to me (labels store the learner's order); ``can_change``: inside the undo window,
    not set aside by the researcher, and my account not paused."""
    me = s.get(Annotator, annotator_id)
    paused = me is None or me.excluded
    rows = s.exec(select(Label, Pair).join(Pair, Pair.id == Label.pair_id)
                  .where(Label.annotator_id == annotator_id).order_by(Label.id.desc()).limit(limit)).all()  # fmt: skip
    return [(lab, pair, SWAP_CHOICE[lab.choice] if lab.swapped else lab.choice,
             not paused and not lab.excluded and (now - lab.created_at).total_seconds() <= undo_s)
            for lab, pair in rows]  # fmt: skip


def today_summary(s: Session, annotator_id: int, now: datetime) -> dict:
    """Labels I gave today (UTC) and my median time per label. No gold numbers: a count that moves on a
    gold answer would tell which pair was gold (RELIABILITY 32); a qualification's outcome is said on the
    queue's empty state once it is final."""
    midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
    times = s.exec(select(Label.response_ms).where(Label.annotator_id == annotator_id,
                                                   Label.created_at >= midnight)).scalars().all()  # fmt: skip
    timed = [t for t in times if t is not None]
    return {"labels_today": len(times), "median_response_ms": statistics.median(timed) if timed else None}
