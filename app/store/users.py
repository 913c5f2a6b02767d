"""Accounts: creating one with a random password (only its hash stored) and checking a login."""

from __future__ import annotations

import re
import secrets

from sqlalchemy import select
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


def check_login(s: Session, name: str, password: str) -> Annotator | None:
    """The account if ``password`` is right, else None."""
    user = s.exec(select(Annotator).where(Annotator.name == name)).scalar_one_or_none()
    if user is None or not user.password_hash or not check_password_hash(user.password_hash, password):
        return None
    return user
