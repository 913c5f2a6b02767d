"""Accounts: creating one with a random password (only its hash stored) and checking a login."""

from __future__ import annotations

import functools
import re
import secrets

from sqlalchemy import select, update
from sqlmodel import Session
from werkzeug.security import check_password_hash, generate_password_hash

from app.store.models import ROLES, Annotator

NAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")


def create_user(s: Session, name: str, role: str) -> str:
    """Add an account and return its new random password (only its hash is stored)."""
    if not NAME_RE.match(name):
        raise ValueError("name must be 1-64 letters, digits or _.@-")
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}")
    if s.exec(select(Annotator.id).where(Annotator.name == name)).first() is not None:
        raise ValueError(f"user {name!r} already exists")
    password = secrets.token_urlsafe(12)
    s.add(Annotator(name=name, role=role, password_hash=generate_password_hash(password)))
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


def end_sessions(s: Session, annotator_id: int) -> None:
    """Invalidate every session cookie of this account (logout, password change)."""
    s.exec(update(Annotator).where(Annotator.id == annotator_id)
           .values(session_version=Annotator.session_version + 1))  # fmt: skip
