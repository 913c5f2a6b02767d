"""What every web process of a deployment must agree on, kept in the database: the secret key.

Session cookies, CSRF tokens, clip names and the keyed draws (which side a pair is shown on, the order
of gold pairs) are all derived from the app's secret. Web processes share only the database (on one
host or several, whatever their instance folders), so the first process to start stores a random key
in one row and every other one reads it, race-free: an INSERT that loses to a concurrent one reads the
winner's row (RELIABILITY 33). ``SECRET_KEY`` in the environment wins everywhere.
"""

from __future__ import annotations

import secrets

from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app.store.engine import transact
from app.store.models import SharedSecret

KEY_NAME = "secret_key"


def _get_or_make(s: Session, seed: str | None) -> str:
    row = s.get(SharedSecret, KEY_NAME)
    if row is not None:
        return row.value
    try:
        with s.begin_nested():
            s.add(SharedSecret(name=KEY_NAME, value=seed or secrets.token_hex(32)))
    except IntegrityError:  # another process stored it first
        pass
    return s.get(SharedSecret, KEY_NAME, populate_existing=True).value


def shared_secret(engine: Engine, seed: str | None = None) -> str:
    """The deployment's secret key, stored by the first process that asks (race-safe); ``seed`` is the key
    that process stores (e.g. an older release's instance file), else a random one."""
    return transact(engine, _get_or_make, seed)
