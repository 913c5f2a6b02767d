"""An annotator's own recent answers (to look back and change one) and today's summary."""

from __future__ import annotations

import statistics
from datetime import datetime

from sqlalchemy import select
from sqlmodel import Session

from app.store.gold import gold_accuracy
from app.store.models import Label, Pair
from app.store.queries import SWAP_CHOICE


def recent_answers(s: Session, annotator_id: int, now: datetime, undo_s: int, limit: int = 10) -> list[tuple]:
    """``(label, pair, pressed, can_change)`` for my last ``limit`` answers, newest first. ``pressed`` is
    the side as it was shown to me (labels store the learner's order); ``can_change``: inside the undo window."""
    rows = s.exec(select(Label, Pair).join(Pair, Pair.id == Label.pair_id)
                  .where(Label.annotator_id == annotator_id).order_by(Label.id.desc()).limit(limit)).all()  # fmt: skip
    return [(lab, pair, SWAP_CHOICE[lab.choice] if lab.swapped else lab.choice,
             (now - lab.created_at).total_seconds() <= undo_s) for lab, pair in rows]  # fmt: skip


def today_summary(s: Session, annotator_id: int, now: datetime) -> dict:
    """Labels I gave today (UTC), my median time per label, and my accuracy on gold pairs (all time)."""
    midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
    times = s.exec(select(Label.response_ms).where(Label.annotator_id == annotator_id,
                                                   Label.created_at >= midnight)).scalars().all()  # fmt: skip
    timed = [t for t in times if t is not None]
    right, answered = gold_accuracy(s, annotator_id)
    return {"labels_today": len(times), "median_response_ms": statistics.median(timed) if timed else None,
            "gold_answered": answered, "gold_accuracy": right / answered if answered else None}
