"""What every web process of a deployment must agree on, kept in the database: the secret key.

Session cookies, CSRF tokens and the keyed draw of which side a pair is shown on are all derived from
the app's secret. On one host it is a file in the instance folder; web processes on several hosts
share only the database, so there the first process to start stores a random key and every other
one reads it (unless ``SECRET_KEY`` is set, which wins everywhere).
"""

from __future__ import annotations

import secrets

from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app.store.engine import transact
from app.store.models import SharedSecret

KEY_NAME = "secret_key"


def _get_or_make(s: Session) -> str:
    row = s.get(SharedSecret, KEY_NAME)
    if row is not None:
        return row.value
    try:
        with s.begin_nested():
            s.add(SharedSecret(name=KEY_NAME, value=secrets.token_hex(32)))
    except IntegrityError:  # another process stored it first
        pass
    return s.get(SharedSecret, KEY_NAME, populate_existing=True).value


def shared_secret(engine: Engine) -> str:
    """The deployment's secret key, stored by the first process that asks (race-safe)."""
    return transact(engine, _get_or_make)
