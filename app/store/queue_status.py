"""Why an annotator finds no pair, and when to look again: the labeling page's empty state.

The learner's heartbeat records its next query session (``Run.next_ask_step``) and its pace
(``Run.steps_per_s``); from those the page says "next pairs in about N s" instead of polling blindly.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import and_, func, select
from sqlmodel import Session

from app.store.gold import gold_copy_answered, qualification
from app.store.models import Annotator, Label, Pair, Run

#: Seconds a freshly asked pair needs before it can be shown (render of the first pair; measured 0.5–2 s).
RENDER_LEAD_S = 3
#: A learner that has not reported for this long is treated as not running.
STALE_S = 30


@dataclass(frozen=True)
class EmptyQueue:
    """What the page shows when no pair is there: a reason code, a sentence, when to ask again."""

    reason: str
    message: str
    retry_after_s: int
    failed_run: Run | None = None  # not_qualified: the run whose checks I failed (the page shows them)


def why_empty(session: Session, annotator_id: int, now: datetime, undo_s: float = 0) -> EmptyQueue:
    """The most useful explanation for ``annotator_id`` finding the queue empty at ``now`` (gold answers
    younger than ``undo_s`` are not judged yet, as in ``app.store.assign``)."""
    me = session.get(Annotator, annotator_id)
    if me is not None and me.excluded:
        return EmptyQueue("excluded", "Your account is paused by the researcher: your answers are not used now.",
                          60)  # fmt: skip
    runs = list(
        session.exec(select(Run).where(Run.status == "running", Run.teacher != "oracle")).scalars()
    )
    if not runs:
        return EmptyQueue("no_run", "No run is asking for labels right now.", 30)
    settled = now - timedelta(seconds=undo_s) if undo_s > 0 else None
    standing = {r.id: qualification(session, annotator_id, r, settled) for r in runs}
    failed = [q for q in standing.values() if q.status == "failed"]
    if len(failed) == len(runs):
        q = failed[0]
        run = next(r for r in runs if standing[r.id] is q)
        return EmptyQueue("not_qualified", f"Your first pairs were check pairs with a known answer: you answered "
                          f"{q.right} of {q.answered} as expected ({q.needed} of {q.first} needed), so this run "
                          "does not use your answers for now. Below is what each check expected; the researcher "
                          "can let you in.", 60, run)  # fmt: skip
    if all(q.status in ("failed", "pending") for q in standing.values()):
        return EmptyQueue("checking", "Your first answers are being checked; they count once they can no longer be "
                          "changed. Next pairs in a few seconds.", max(1, min(30, int(undo_s) + 1)))  # fmt: skip
    runs = [r for r in runs if standing[r.id].status != "failed"]
    ids = [r.id for r in runs]
    mine = select(Label.pair_id).where(Label.annotator_id == annotator_id)
    open_pairs = and_(Pair.run_id.in_(ids), Pair.labels_count < Pair.labels_wanted, Pair.id.not_in(mine),
                      ~gold_copy_answered(annotator_id))  # not the originals of gold pairs I answered
    rendering = _count(session, open_pairs, Pair.render_status.in_(("pending", "rendering")))
    if rendering:
        return EmptyQueue("rendering", f"{_pairs(rendering)} being prepared; the first is ready in a few seconds.", 2)
    held = _count(
        session, open_pairs, Pair.render_status == "ready", Pair.reserved_by.is_not(None),
        Pair.reserved_until >= now,
    )  # fmt: skip
    if held:
        return EmptyQueue("held", f"The {_pairs(held)} left with other annotators right now.", 5)
    return min((_learner_eta(r, now) for r in runs), key=lambda e: e.retry_after_s)


def _learner_eta(run: Run, now: datetime) -> EmptyQueue:
    """From the run's heartbeat: when its learner posts the next pairs."""
    quiet_s = (now - run.updated_at).total_seconds() if run.updated_at else 0
    if quiet_s > STALE_S:
        return EmptyQueue("learner_down", f"The learner has not reported for {int(quiet_s)} s; new pairs come "
                          "once it runs again.", 30)  # fmt: skip
    if run.next_ask_step is None:
        if run.budget and run.labels_used >= run.budget:
            return EmptyQueue("budget", "This run has all the labels its budget asks for. Thank you!", 60)
        return EmptyQueue("starting", "The learner is starting; new pairs come shortly.", 5)
    pace = run.steps_per_s or 0.0
    if pace <= 0:
        return EmptyQueue("fitting", "The learner is updating its reward model; new pairs come shortly.", 5)
    eta = max(0.0, run.next_ask_step - run.env_steps) / pace + RENDER_LEAD_S
    return EmptyQueue("training", f"The learner is training; next pairs in about {_seconds(eta)}.",
                      int(min(30, max(2, eta / 2))))  # fmt: skip


def _count(session: Session, *where) -> int:
    return session.exec(select(func.count()).select_from(Pair).where(*where)).scalar_one()


def _pairs(n: int) -> str:
    return "1 pair is" if n == 1 else f"{n} pairs are"


def _seconds(s: float) -> str:
    if s < 90:
        return f"{max(1, round(s))} s"
    return f"{round(s / 60)} min"

