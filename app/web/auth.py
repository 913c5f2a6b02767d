"""Blueprint: login and logout, roles, CSRF and the login rate limit.

Every route needs a login except ``ALLOW_ANONYMOUS`` (401 for the API when nobody is logged in, before
any CSRF check, so an expired session reads as one); every state-changing request needs the session's
CSRF token as the ``csrf_token`` form field or the ``X-CSRFToken`` header; bad logins are rate-limited
per (address, name) and per name in the database (``app.store.login_limit``). A session cookie carries
the account's ``session_version``: logout and a password change bump it, which ends every session of
the account (RELIABILITY 24); a password change then logs this browser in again.
"""

from __future__ import annotations

import functools
import hmac
import secrets
import time
import unicodedata
from dataclasses import dataclass, fields
from urllib.parse import unquote, urlsplit

from flask import Blueprint, abort, current_app, g, redirect, render_template, request, session, url_for
from sqlalchemy import bindparam, select
from sqlmodel import Session

from app.config import Settings
from app.store import db, login_limit
from app.store.models import Annotator
from app.store.queries import release_all
from app.store.users import check_login, end_sessions, set_password

bp = Blueprint("auth", __name__)

ALLOW_ANONYMOUS = {"auth.login", "healthz", "static"}
#: All a logged-in account may reach while its printed one-time password is unchanged (RELIABILITY 35).
BEFORE_PASSWORD_CHANGE = {"auth.change_password", "auth.logout", "auth.login", "healthz", "static"}
UNSAFE_METHODS = {"POST", "PUT", "PATCH", "DELETE"}
#: A logged-in session's cookie is signed again (its expiry moved on) at most this often, not on every
#: response (``SESSION_REFRESH_EACH_REQUEST`` is off): signing was ~5 % of an answered pair's CPU. The
#: price: a session may end up to this much before ``session_hours`` after its last request.
SESSION_REFRESH_S = 300


# ---- the logged-in account ------------------------------------------------------------------


@dataclass(frozen=True)
class Account:
    """The logged-in account as a request reads it: a snapshot, never written back (changes go through
    ``app.store.users`` by id). Loaded by one Core SELECT: an ORM load was a sixth of an answer's CPU."""

    id: int
    name: str
    role: str
    session_version: int
    excluded: bool
    must_change_password: bool
    admin: bool


_ACCOUNT = select(*(Annotator.__table__.c[f.name] for f in fields(Account))).where(
    Annotator.__table__.c.id == bindparam("uid"))  # fmt: skip


def current_user() -> Account | None:
    """The logged-in account of this request (loaded once), or None."""
    if "user" not in g:
        uid = session.get("uid")
        row = db.session().connection().execute(_ACCOUNT, {"uid": uid}).first() if uid is not None else None
        user = Account(*row) if row is not None else None
        # A cookie from before the account's last logout carries an older version: nobody is logged in.
        g.user = user if user is not None and session.get("sv") == user.session_version else None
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
    """``before_request``: login for everything not allow-listed (RELIABILITY 25), then CSRF on unsafe
    methods."""
    view = current_app.view_functions.get(request.endpoint or "")
    if getattr(view, "preflab_writes", False) and session.get("uid") is not None:
        db.begin_write()  # the account read below and the view's write: one connection
    user = current_user()
    wants_page = request.method == "GET" and not request.path.startswith(("/api/", "/media/", "/export"))
    if request.endpoint not in ALLOW_ANONYMOUS and user is None:
        if wants_page and request.endpoint is not None:
            return redirect(url_for("auth.login", next=request.full_path.rstrip("?")))
        abort(401, "login required")
    if user is not None and user.must_change_password and request.endpoint not in BEFORE_PASSWORD_CHANGE:
        if wants_page and request.endpoint is not None:
            return redirect(url_for("auth.change_password"))
        abort(403, "change your one-time password first (/account/password)")
    if request.method in UNSAFE_METHODS and not _csrf_ok():
        abort(400, "missing or bad CSRF token")
    if user is not None and (now := int(time.time())) - session.get("t", 0) >= SESSION_REFRESH_S:
        session["t"] = now  # modified: Flask sends the cookie again, with a new expiry
    return None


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


def safe_next(target: str) -> str | None:
    """``target`` if it is a path on this site (RELIABILITY 23), else None: no scheme or host, no
    backslash or control character, before or after percent-decoding (browsers drop tabs, so
    ``/<tab>/evil.com`` would become ``//evil.com``)."""
    for text in (target, unquote(target)):
        if not text.startswith("/") or text.startswith("//") or "\\" in text:
            return None
        if any(unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp") for ch in text):
            return None
        parts = urlsplit(text)
        if parts.scheme or parts.netloc:
            return None
    return target


def _home(user: Annotator) -> str:
    return url_for("research.dashboard") if user.role == "researcher" else url_for("annotate.page")


@bp.route("/login", methods=["GET", "POST"])
def login():
    """The login form; a good login starts a fresh session."""
    nxt = request.values.get("next", "")
    if request.method == "GET":
        return render_template("auth/login.html", error=None, next=safe_next(nxt) or "")
    cfg: Settings = current_app.config["PREFLAB"]
    name = request.form.get("username", "")[:128]
    user, refused = _checked(name, request.form.get("password", ""))
    if refused:
        minutes = max(1, round(cfg.login_window_seconds / 60))
        error = f"Too many bad logins for this name; wait {minutes} minute{'s' * (minutes > 1)} and try again."
        return render_template("auth/login.html", error=error, next=safe_next(nxt) or ""), 429
    if user is None:
        return render_template("auth/login.html", error="Wrong name or password.", next=safe_next(nxt) or ""), 401
    session.clear()  # fresh session at login: no fixation, a new CSRF token
    session.permanent = True
    session["uid"], session["sv"] = user.id, user.session_version
    csrf_token()
    return redirect(safe_next(nxt) or _home(user))


def _checked(name: str, password: str) -> tuple[Annotator | None, bool]:
    """``(account, refused)`` for a password check through the database-backed limit (login and password
    change alike): refused (429) when this address has used up its tries for the name, or when the name
    has and the password is wrong; a wrong password is counted."""
    cfg: Settings = current_app.config["PREFLAB"]
    address, now = request.remote_addr or "?", cfg.clock()
    blocked, over_name = login_limit.standing(db.session(), address, name, now, cfg.login_window_seconds,
                                              cfg.login_attempts, cfg.login_attempts_per_name)  # fmt: skip
    if blocked:
        return None, True
    user = check_login(db.session(), name, password)
    if user is None:
        db.write(login_limit.record_failure, address, name, now, cfg.login_window_seconds)
    return user, user is None and over_name


@bp.post("/logout")
def logout():
    """End every session of this account (the cookie's version is outdated) and give back its pairs."""
    user = current_user()
    if user is not None:
        db.write(_logout, user.id)
    session.clear()
    return redirect(url_for("auth.login"))


def _logout(s: Session, annotator_id: int) -> None:
    end_sessions(s, annotator_id)
    release_all(s, annotator_id, current_app.config["PREFLAB"].clock())


@bp.route("/account/password", methods=["GET", "POST"])
def change_password():
    """Change my password (the current one first): every other session of the account ends."""
    user = current_user()
    assert user is not None and user.id is not None  # the login guard ran first
    first = user.must_change_password
    if request.method == "GET":
        return render_template("auth/password.html", error=None, done=False, first=first)
    current, new = request.form.get("current", ""), request.form.get("new", "")
    checked, refused = _checked(user.name, current)
    if refused:
        return render_template("auth/password.html", error="Too many wrong passwords; wait a minute and try again.",
                               done=False, first=first), 429  # fmt: skip
    if checked is None:
        return render_template("auth/password.html", error="The current password is wrong.", done=False,
                               first=first), 400  # fmt: skip
    if new != request.form.get("confirm", ""):
        return render_template("auth/password.html", error="The two new passwords differ.", done=False,
                               first=first), 400  # fmt: skip
    if new == current:
        return render_template("auth/password.html", error="The new password must differ from the current one.",
                               done=False, first=first), 400  # fmt: skip
    try:
        version = db.write(set_password, user.id, new)
    except ValueError as exc:
        return render_template("auth/password.html", error=str(exc), done=False, first=first), 400
    session.clear()  # a fresh session on the new version: this browser stays logged in, no other does
    session.permanent = True
    session["uid"], session["sv"] = user.id, version
    csrf_token()
    return render_template("auth/password.html", error=None, done=True, first=False)
