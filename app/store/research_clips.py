"""Clips only researchers watch: an oracle run's pairs are never rendered for annotators, so the research
view asks for one pair's clips when a researcher opens it (``request_render``); the render workers take it
after every pair people wait for (``app.render.worker``). Pseudo-label samples are queued as they are
written (``app.store.pseudo``)."""

from __future__ import annotations

from sqlalchemy import update
from sqlmodel import Session

from app.store.models import Pair
from app.store.payload import decode_payload

#: Statuses a research pair may be queued from: never rendered (an oracle or imported pair), or failed before.
QUEUEABLE = ("imported", "failed")


def has_states(pair: Pair) -> bool:
    """Whether the pair's payload carries physics states for both clips (imports may not)."""
    arrays = decode_payload(pair.payload)
    return all(arrays.get(f"{side}_states") is not None and arrays[f"{side}_states"].size > 0
               for side in ("left", "right"))  # fmt: skip


def request_render(s: Session, pair_id: str) -> dict:
    """Queue the clips of a pair nobody labels (``labels_wanted = 0``, not gold) that has none; nothing to do
    for one rendered or queued already. ``{"pair_id", "render_status"}``; LookupError for an unknown pair,
    ValueError for a pair people label (the queue renders those) or one without physics states."""
    pair = s.get(Pair, pair_id)
    if pair is None:
        raise LookupError(f"no pair {pair_id}")
    if pair.render_status not in QUEUEABLE:
        return {"pair_id": pair_id, "render_status": pair.render_status}
    if pair.labels_wanted > 0 or pair.gold_answer is not None:
        raise ValueError("pairs people label are rendered by the labeling queue, not on request")
    if not has_states(pair):
        raise ValueError("this pair stores no physics states: its clips cannot be rendered")
    s.exec(update(Pair).where(Pair.id == pair_id, Pair.render_status.in_(QUEUEABLE))
           .values(render_status="pending", render_attempts=0, render_error=None, render_lease_until=None))  # fmt: skip
    return {"pair_id": pair_id, "render_status": "pending"}
