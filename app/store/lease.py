"""One learner per run (RELIABILITY 21): a lease row per run, taken with one conditional write, kept
alive by a heartbeat, and free again once it expires or its holder lets go.

Every function takes a ``Session`` and an explicit ``now`` and is meant for ``db.transact``.
"""

from __future__ import annotations

import os
import socket
from datetime import datetime, timedelta

from sqlalchemy import delete, or_, update
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app.store.models import LearnerLease

TTL_S = 15.0
"""A lease not renewed for this long is free: a dead learner's run can be taken over."""
HEARTBEAT_S = 2.0
"""How often a live learner renews its lease (and reports progress)."""


def holder_id(pid: int | None = None) -> str:
    """``host:pid`` of a learner process."""
    return f"{socket.gethostname()}:{pid or os.getpid()}"


class LeaseHeld(RuntimeError):
    """Another live learner holds the run."""


def acquire(s: Session, run_id: str, holder: str, now: datetime, ttl_s: float = TTL_S) -> LearnerLease:
    """Take the run's lease for ``holder``; raise ``LeaseHeld`` if a live lease belongs to someone else."""
    until = now + timedelta(seconds=ttl_s)
    pid = int(holder.rsplit(":", 1)[1]) if holder.rsplit(":", 1)[-1].isdigit() else None
    fields = {"holder": holder, "pid": pid, "started_at": now, "heartbeat_at": now, "expires_at": until}
    won = s.exec(
        update(LearnerLease)
        .where(
            LearnerLease.run_id == run_id, or_(LearnerLease.expires_at < now, LearnerLease.holder == holder)
        )
        .values(**fields, resumed_step=None, resumed_labels=None)
    ).rowcount
    if won != 1:
        current = s.get(LearnerLease, run_id, populate_existing=True)
        if current is not None:
            raise LeaseHeld(
                f"run {run_id} already has a learner ({current.holder}, "
                f"lease until {current.expires_at:%H:%M:%S})"
            )
        try:
            with s.begin_nested():
                s.add(LearnerLease(run_id=run_id, **fields))
        except IntegrityError as exc:  # a concurrent starter inserted first
            raise LeaseHeld(f"run {run_id} already has a learner") from exc
    s.flush()
    return s.get(LearnerLease, run_id, populate_existing=True)


def renew(s: Session, run_id: str, holder: str, now: datetime, ttl_s: float = TTL_S) -> bool:
    """Extend ``holder``'s lease; False when it is no longer the holder (it must stop)."""
    return (
        s.exec(
            update(LearnerLease)
            .where(LearnerLease.run_id == run_id, LearnerLease.holder == holder)
            .values(heartbeat_at=now, expires_at=now + timedelta(seconds=ttl_s))
        ).rowcount
        == 1
    )


def note_resume(s: Session, run_id: str, holder: str, step: int, labels: int) -> None:
    """Record where the holder's learner started from (its checkpoint's counters)."""
    s.exec(
        update(LearnerLease)
        .where(LearnerLease.run_id == run_id, LearnerLease.holder == holder)
        .values(resumed_step=step, resumed_labels=labels)
    )


def release(s: Session, run_id: str, holder: str) -> bool:
    """Give the lease up (a learner on its way out, or the supervisor that saw it die)."""
    return (
        s.exec(
            delete(LearnerLease).where(LearnerLease.run_id == run_id, LearnerLease.holder == holder)
        ).rowcount
        == 1
    )
