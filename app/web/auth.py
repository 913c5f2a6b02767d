"""Blueprint: login and logout, roles, CSRF and the login rate limit.

Every route needs a login except ``ALLOW_ANONYMOUS``; every state-changing request needs the session's
CSRF token as the ``csrf_token`` form field or the ``X-CSRFToken`` header; bad logins are rate-limited
per client address.
"""

from __future__ import annotations

import functools
import hmac
import secrets
import threading
from collections import defaultdict, deque
from collections.abc import Callable
from datetime import datetime, timedelta

from flask import Blueprint, abort, current_app, g, redirect, render_template, request, session, url_for
from sqlalchemy import update
from sqlmodel import Session

from app.store import db
from app.store.models import Annotator, Pair
from app.store.users import check_login

bp = Blueprint("auth", __name__)

ALLOW_ANONYMOUS = {"auth.login", "healthz", "static"}
UNSAFE_METHODS = {"POST", "PUT", "PATCH", "DELETE"}


class LoginLimiter:
    """Counts bad logins per key in a sliding window; thread-safe, in memory (one server process)."""

    def __init__(self, max_failures: int, window_s: int, clock: Callable[[], datetime]):
        self.max_failures, self.window, self.clock = max_failures, timedelta(seconds=window_s), clock
        self._fails: dict[str, deque[datetime]] = defaultdict(deque)
        self._lock = threading.Lock()

    def _recent(self, key: str) -> deque[datetime]:
        q, cutoff = self._fails[key], self.clock() - self.window
        while q and q[0] <= cutoff:
            q.popleft()
        return q

    def blocked(self, key: str) -> bool:
        """True when ``key`` has used up its bad logins in the window."""
        with self._lock:
            return len(self._recent(key)) >= self.max_failures

    def failed(self, key: str) -> None:
        """Record one bad login."""
        with self._lock:
            self._recent(key).append(self.clock())


# ---- the logged-in account ------------------------------------------------------------------


def current_user() -> Annotator | None:
    """The logged-in account of this request (loaded once), or None."""
    if "user" not in g:
        uid = session.get("uid")
        g.user = db.session().get(Annotator, uid) if uid is not None else None
    return g.user


# ---- CSRF ----------------------------------------------------------------------------------------


def csrf_token() -> str:
    """This session's CSRF token, created on first use."""
    if "csrf" not in session:
        session["csrf"] = secrets.token_urlsafe(32)
    return session["csrf"]


def _csrf_ok() -> bool:
    sent = request.headers.get("X-CSRFToken") or request.form.get("csrf_token", "")
    want = session.get("csrf", "")
    return bool(want) and hmac.compare_digest(sent.encode(), want.encode())


def guard() -> object | None:
    """``before_request``: CSRF on unsafe methods, then login for everything not allow-listed."""
    if request.method in UNSAFE_METHODS and not _csrf_ok():
        abort(400, "missing or bad CSRF token")
    if request.endpoint in ALLOW_ANONYMOUS or current_user() is not None:
        return None
    wants_page = request.method == "GET" and not request.path.startswith(("/api/", "/media/", "/export"))
    if wants_page and request.endpoint is not None:
        return redirect(url_for("auth.login", next=request.path))
    abort(401, "login required")


def role_required(role: str):
    """Decorator: 403 unless the logged-in account has ``role``."""

    def wrap(view):
        @functools.wraps(view)
        def inner(*args, **kwargs):
            user = current_user()
            if user is None:
                abort(401, "login required")
            if user.role != role:
                abort(403, f"{role}s only")
            return view(*args, **kwargs)

        return inner

    return wrap


# ---- views ---------------------------------------------------------------------------------------


def _home(user: Annotator) -> str:
    return url_for("research.dashboard") if user.role == "researcher" else url_for("annotate.page")


@bp.route("/login", methods=["GET", "POST"])
def login():
    """The login form; a good login starts a fresh session."""
    if request.method == "GET":
        return render_template("auth/login.html", error=None, next=request.args.get("next", ""))
    limiter: LoginLimiter = current_app.extensions["preflab.login_limiter"]
    key = request.remote_addr or "?"
    if limiter.blocked(key):
        abort(429, "too many bad logins; wait a minute")
    name, password = request.form.get("username", ""), request.form.get("password", "")
    user = check_login(db.session(), name, password)
    if user is None:
        limiter.failed(key)
        return render_template("auth/login.html", error="Wrong name or password.", next=""), 401
    session.clear()  # fresh session at login: no fixation, a new CSRF token
    session.permanent = True
    session["uid"] = user.id
    csrf_token()
    nxt = request.form.get("next", "")
    return redirect(nxt if nxt.startswith("/") and not nxt.startswith("//") else _home(user))


@bp.post("/logout")
def logout():
    """End the session and give back any pair held for this account."""
    user = current_user()
    if user is not None:
        db.write(_release_all, user.id)
    session.clear()
    return redirect(url_for("auth.login"))


def _release_all(s: Session, annotator_id: int) -> None:
    s.exec(update(Pair).where(Pair.reserved_by == annotator_id).values(reserved_by=None, reserved_until=None))
