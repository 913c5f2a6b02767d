"""The login rate limit, counted in the database so every web process (and host) shares it.

Bad logins are counted per (client address, username) and per username in a sliding window; a key
over its limit is refused before the password is checked. Rows older than the window are deleted as
new ones arrive, so the table stays small.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import delete, func, select
from sqlmodel import Session

from app.store.models import LoginFailure


def keys(address: str, name: str) -> tuple[str, str]:
    """The two counters a login attempt touches: ``(address|name, name)``."""
    return f"{address}|{name}", f"|{name}"


def blocked(s: Session, address: str, name: str, now: datetime, window_s: int, per_pair: int,
            per_name: int) -> bool:  # fmt: skip
    """True when the (address, name) pair or the name alone has used up its bad logins in the window."""
    pair_key, name_key = keys(address, name)
    since = now - timedelta(seconds=window_s)
    counts = dict(s.exec(
        select(LoginFailure.key, func.count()).where(LoginFailure.key.in_((pair_key, name_key)),
                                                     LoginFailure.at > since).group_by(LoginFailure.key)
    ).all())  # fmt: skip
    return counts.get(pair_key, 0) >= per_pair or counts.get(name_key, 0) >= per_name


def record_failure(s: Session, address: str, name: str, now: datetime, window_s: int) -> None:
    """Count one bad login on both keys and forget failures older than the window."""
    s.exec(delete(LoginFailure).where(LoginFailure.at <= now - timedelta(seconds=window_s)))
    for key in keys(address, name):
        s.add(LoginFailure(key=key, at=now))
