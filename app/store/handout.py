"""What the labeling page needs of a pair it hands out: a snapshot read by Core, without the payload.

A hand-out used to be an ORM ``Pair``: every claim read back the segments' payload (the blob the render
workers replay, kilobytes a pair) and its JSON columns, and built an identity-mapped object the view only
read a dozen fields of (issue 28). ``Handout`` is those fields, frozen; it is never written back.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from datetime import datetime

from sqlalchemy import bindparam, select
from sqlmodel import Session

from app.store.models import Pair


@dataclass(frozen=True)
class Handout:
    """A pair as the labeling page sees it: ids, env, timing, clip names, gold answer, reservation."""

    id: str
    run_id: str
    env: str
    segment_length: int
    fps: int | None
    left_clip: str | None
    right_clip: str | None
    left_clip_webm: str | None
    right_clip_webm: str | None
    gold_answer: str | None
    reserved_until: datetime | None


#: The pairs columns of a ``Handout``, in its field order (a ``RETURNING`` or ``SELECT`` list).
COLUMNS = tuple(Pair.__table__.c[f.name] for f in fields(Handout))
_BY_ID = select(*COLUMNS).where(Pair.__table__.c.id == bindparam("pair_id"))


def from_row(row) -> Handout | None:
    """A ``Handout`` from a row of ``COLUMNS`` (None stays None)."""
    return None if row is None else Handout(*row)


def handout(session: Session, pair_id: str) -> Handout | None:
    """The hand-out view of ``pair_id`` (None if there is no such pair), read on the session's connection."""
    return from_row(session.connection().execute(_BY_ID, {"pair_id": pair_id}).first())
