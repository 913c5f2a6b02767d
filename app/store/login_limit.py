"""The login rate limit, counted in the database so every web process (and host) shares it.

Bad logins (and wrong current passwords on the password form) are counted per (client address,
username) and per username in a sliding window. Over the (address, name) limit, a try is refused before
the password is checked. Over the per-name limit, the password is still checked and a right one passes:
a flood of guesses from many addresses slows that name's guessing down, but never locks its owner out
(RELIABILITY 35, 36). Rows older than the window are deleted as new ones arrive, so the table stays small.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import delete, func, select
from sqlmodel import Session

from app.store.models import LoginFailure


def keys(address: str, name: str) -> tuple[str, str]:
    """The two counters a login attempt touches: ``(address|name, name)``."""
    return f"{address}|{name}", f"|{name}"


def standing(s: Session, address: str, name: str, now: datetime, window_s: int, per_pair: int,
             per_name: int) -> tuple[bool, bool]:  # fmt: skip
    """``(blocked, over_name)``: this (address, name) has used up its bad logins in the window (refuse
    without checking), and the name alone has (check; a wrong password then answers 429)."""
    pair_key, name_key = keys(address, name)
    since = now - timedelta(seconds=window_s)
    counts = dict(s.exec(
        select(LoginFailure.key, func.count()).where(LoginFailure.key.in_((pair_key, name_key)),
                                                     LoginFailure.at > since).group_by(LoginFailure.key)
    ).all())  # fmt: skip
    return counts.get(pair_key, 0) >= per_pair, counts.get(name_key, 0) >= per_name


def record_failure(s: Session, address: str, name: str, now: datetime, window_s: int) -> None:
    """Count one bad login on both keys and forget failures older than the window."""
    s.exec(delete(LoginFailure).where(LoginFailure.at <= now - timedelta(seconds=window_s)))
    for key in keys(address, name):
        s.add(LoginFailure(key=key, at=now))
