"""Accounts: creating one with a random password (only its hash stored), checking a login, excluding one
(or one of its answers, or an oracle's answer the researcher judges wrong)."""

from __future__ import annotations

import functools
import re
import secrets

from sqlalchemy import select, update
from sqlmodel import Session
from werkzeug.security import check_password_hash, generate_password_hash

from app.store.models import ROLES, Annotator, Label, Pair

NAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")


def create_user(s: Session, name: str, role: str, one_time: bool = False, admin: bool = False) -> str:
    """Add an account and return its new random password (only its hash is stored). ``one_time``: the
    password must be changed at first login; ``admin``: the account may create researchers."""
    if not NAME_RE.match(name):
        raise ValueError("name must be 1-64 letters, digits or _.@-")
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}")
    if s.exec(select(Annotator.id).where(Annotator.name == name)).first() is not None:
        raise ValueError(f"user {name!r} already exists")
    if role == "researcher" and not admin:  # the first researcher is the admin, however it was made
        admin = s.exec(select(Annotator.id).where(Annotator.admin.is_(True))).first() is None
    password = secrets.token_urlsafe(12)
    s.add(Annotator(name=name, role=role, password_hash=generate_password_hash(password),
                    must_change_password=one_time, admin=admin))  # fmt: skip
    s.flush()
    return password


@functools.cache
def _dummy_hash() -> str:
    return generate_password_hash(secrets.token_urlsafe(12))


def check_login(s: Session, name: str, password: str) -> Annotator | None:
    """The account if ``password`` is right, else None; an unknown name costs one hash check too, so the
    answer's timing does not tell which names exist (RELIABILITY 26)."""
    user = s.exec(select(Annotator).where(Annotator.name == name)).scalar_one_or_none()
    stored = user.password_hash if user is not None and user.password_hash else _dummy_hash()
    ok = check_password_hash(stored, password)
    return user if ok and user is not None and user.password_hash else None


MIN_PASSWORD = 10


def set_password(s: Session, annotator_id: int, password: str) -> int:
    """Store a new password (its hash) and end every session of the account; returns the new session
    version, for the session that made the change."""
    if len(password) < MIN_PASSWORD or len(password) > 256:
        raise ValueError(f"a password has {MIN_PASSWORD} to 256 characters")
    user = s.get(Annotator, annotator_id)
    if user is None:
        raise LookupError("no such account")
    user.password_hash = generate_password_hash(password)
    user.must_change_password = False
    user.session_version += 1
    s.add(user)
    s.flush()
    return user.session_version


def end_sessions(s: Session, annotator_id: int) -> None:
    """Invalidate every session cookie of this account (logout, password change)."""
    s.exec(update(Annotator).where(Annotator.id == annotator_id)
           .values(session_version=Annotator.session_version + 1))  # fmt: skip


def set_excluded(s: Session, name: str, excluded: bool) -> dict:
    """Exclude an annotator (or let them label again). Excluding flags every answer they gave on ordinary
    pairs (kept in SQL, ``excluded`` in the export), gives those pairs back to the queue so someone else
    answers them, and stops handing them pairs; learners are told of answers already delivered
    (``SQLTeacher.withdrawn``, RELIABILITY 30). Including again only reopens the queue to them: the
    answers flagged before stay excluded, so nothing is counted twice."""
    user = s.exec(select(Annotator).where(Annotator.name == name)).scalar_one_or_none()
    if user is None:
        raise LookupError(f"no user {name!r}")
    user.excluded = excluded
    s.add(user)
    flagged = reopened = 0
    if excluded:
        labels = s.exec(
            select(Label)
            .join(Pair, Pair.id == Label.pair_id)
            .where(Label.annotator_id == user.id, Label.excluded.is_(False), Pair.gold_answer.is_(None))
        ).scalars().all()  # fmt: skip
        reopened = sum(_set_aside(s, label) for label in labels)
        flagged = len(labels)
        s.exec(update(Pair).where(Pair.reserved_by == user.id).values(reserved_by=None, reserved_until=None))
    s.flush()
    return {"name": name, "excluded": excluded, "labels_flagged": flagged, "pairs_reopened": reopened}


def _set_aside(s: Session, label: Label) -> bool:
    """Flag one answer excluded (kept in SQL, ``excluded`` in the export, never given to a learner again;
    one already delivered is withdrawn by ``SQLTeacher.withdrawn``) and give its pair back to the queue, so
    someone else answers it; returns whether the pair was reopened."""
    label.excluded = True
    s.add(label)
    return s.exec(
        update(Pair).where(Pair.id == label.pair_id, Pair.labels_count > 0)
        .values(labels_count=Pair.labels_count - 1)
    ).rowcount == 1  # fmt: skip


def exclude_label(s: Session, label_id: int) -> dict:
    """Exclude one answer. A person's, as excluding its annotator excludes each of theirs (``set_excluded``),
    their other answers untouched: its pair is reopened. An oracle's on an oracle pair (one the researcher
    judges wrong): flagged, nothing reopened (an oracle pair is never asked of people), and the run's
    ``SQLTeacher`` answers the pair as a skip instead, so its learner drops the answer (``withdrawals``).
    LookupError for an unknown label; ValueError for an answer on a gold pair (those only measure annotators and
    never reach a learner) or a mixed run's oracle audit of a person's pair (never given to the learner either).
    Excluding an excluded answer changes nothing. ``answered_as_skip``: whether the learner gets a skip."""
    label = s.get(Label, label_id)
    if label is None:
        raise LookupError(f"no label {label_id}")
    pair = s.get(Pair, label.pair_id)
    if pair is not None and pair.gold_answer is not None:
        raise ValueError("answers on gold pairs never reach the learner; exclude the annotator instead")
    oracle = label.source == "oracle" and pair is not None and (pair.meta or {}).get("teacher") == "oracle"
    if label.source != "human" and not oracle:
        raise ValueError("an oracle's audit of a person's pair never reaches the learner: nothing to exclude")
    if oracle:
        label.excluded, reopened = True, False
        s.add(label)
    else:
        reopened = False if label.excluded else _set_aside(s, label)
    s.flush()
    return {"label_id": label_id, "pair_id": label.pair_id, "excluded": True, "pair_reopened": reopened,
            "answered_as_skip": oracle}  # fmt: skip
