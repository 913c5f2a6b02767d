"""Access: login, roles, CSRF, cookies, secret key, headers, rate limit (RELIABILITY 1, 2, 4-8)."""

from __future__ import annotations

import re

import pytest

from app import create_app
from app.config import Settings
from app.store.models import Annotator, Run

ANON_OK = {"/login", "/healthz", "/static/style.css"}


def _concrete(rule) -> str:
    return re.sub(r"<(?:[^:>]+:)?([^>]+)>", lambda m: "x.mp4" if m.group(1) == "name" else "x", rule.rule)


def test_every_route_needs_login_but_the_allow_list(app):
    """RELIABILITY 1: walk the url map with an anonymous client."""
    c = app.test_client()
    seen = 0
    for rule in app.url_map.iter_rules():
        path = _concrete(rule).replace("<path:filename>", "style.css").replace("/x", "/x", 1)
        if rule.endpoint == "static":
            path = "/static/style.css"
        for method in sorted(rule.methods - {"HEAD", "OPTIONS"}):
            r = c.open(path, method=method)
            r.close()
            seen += 1
            if path in ANON_OK and method == "GET":
                assert r.status_code == 200, path
            elif method == "GET":
                assert r.status_code in (302, 401), (method, path, r.status_code)
            else:  # unsafe methods fail CSRF (400) before anything else, or need login (401)
                assert r.status_code in (400, 401), (method, path, r.status_code)
    assert seen >= 20


ROLE_TABLE = [
    ("annotator", "GET", "/", 200),
    ("annotator", "GET", "/api/me/progress", 200),
    ("annotator", "GET", "/research", 403),
    ("annotator", "GET", "/api/runs", 403),
    ("annotator", "POST", "/api/runs/run1/start", 403),
    ("annotator", "PUT", "/api/runs/run1/teacher", 403),
    ("annotator", "GET", "/api/runs/run1/metrics", 403),
    ("annotator", "GET", "/api/agreement", 403),
    ("annotator", "GET", "/export.jsonl", 403),
    ("annotator", "POST", "/import", 403),
    ("annotator", "POST", "/api/users", 403),
    ("researcher", "GET", "/research", 200),
    ("researcher", "GET", "/api/runs", 200),
    ("researcher", "GET", "/export.jsonl", 200),
    ("researcher", "GET", "/api/agreement", 200),
    ("researcher", "GET", "/", 200),
]


@pytest.mark.parametrize(("role", "method", "path", "status"), ROLE_TABLE)
def test_roles(client_as, role, method, path, status, rows, add_pairs):
    """RELIABILITY 2: only researchers export, import, manage users and runs."""
    add_pairs(1)
    c = client_as(role)
    r = c.open(
        path, method=method, json={"teacher": "oracle", "name": "zed"}, headers={"X-CSRFToken": c.csrf}
    )
    assert r.status_code == status
    if status == 403:
        assert rows(Annotator, Annotator.name == "zed") == 0
        assert rows(Run, Run.status != "running") == 0 and rows(Run, Run.teacher != "human") == 0


def test_login_good_bad_and_fresh_session(app, make_user, auth_helpers):
    login, csrf_of = auth_helpers
    acct = make_user("ann")
    c = app.test_client()
    c.get("/login")
    before = csrf_of(c)
    bad = c.post("/login", data={"username": "ann", "password": "nope", "csrf_token": before})
    assert bad.status_code == 401 and b"Wrong name or password" in bad.data
    ok = login(c, acct)
    assert ok.status_code == 302 and ok.headers["Location"] == "/"
    assert csrf_of(c) and csrf_of(c) != before  # a fresh session at login
    researcher = make_user("rita", "researcher")
    c2 = app.test_client()
    assert login(c2, researcher).headers["Location"] == "/research"


def test_login_next_is_only_local(app, make_user, auth_helpers):
    login, csrf_of = auth_helpers
    acct = make_user("ann")
    c = app.test_client()
    c.get("/login")
    r = c.post(
        "/login",
        data={
            "username": "ann",
            "password": acct.password,
            "csrf_token": csrf_of(c),
            "next": "//evil.example/",
        },
    )
    assert r.headers["Location"] == "/"


def test_logout_needs_csrf_and_ends_session(client_as):
    c = client_as()
    assert c.post("/logout").status_code == 400
    assert c.post("/logout", data={"csrf_token": c.csrf}).status_code == 302
    assert c.get("/api/me/progress").status_code == 401


def test_csrf_required_on_every_post(client_as, add_pairs, rows):
    """RELIABILITY 4: JSON POSTs without X-CSRFToken, or with a wrong one, are refused; nothing written."""
    c = client_as("researcher")
    (pid,) = add_pairs(1)
    c.get("/api/pairs/next")
    for headers in ({}, {"X-CSRFToken": "wrong"}):
        assert c.post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers=headers).status_code == 400
        assert c.post("/api/runs/run1/stop", headers=headers).status_code == 400
        assert c.put("/api/runs/run1/teacher", json={"teacher": "oracle"}, headers=headers).status_code == 400
    assert rows() == 0 and rows(Run, Run.status == "running") == 1
    anon = c.application.test_client()
    assert anon.post("/login", data={"username": "x", "password": "y"}).status_code == 400


def test_session_cookie_flags(app, make_user, auth_helpers):
    login, csrf_of = auth_helpers
    """RELIABILITY 5: HttpOnly, SameSite=Lax, bounded lifetime."""
    acct = make_user("ann")
    c = app.test_client()
    c.get("/login")
    r = c.post("/login", data={"username": "ann", "password": acct.password, "csrf_token": csrf_of(c)})
    cookie = r.headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Lax" in cookie and "Expires=" in cookie
    assert "Secure" not in cookie


def test_secure_cookie_behind_tls(tmp_path):
    app = create_app(Settings(instance_path=tmp_path, secret_key="k", secure_cookies=True))
    assert app.config["SESSION_COOKIE_SECURE"] is True
    app.extensions["preflab.engine"].dispose()


def test_secret_key_from_env_or_the_database(tmp_path, monkeypatch):
    """RELIABILITY 6, 33: never a constant; generated once per deployment (database), whatever the
    instance folder; an older release's instance file seeds it, so an upgrade logs nobody out."""
    monkeypatch.delenv("SECRET_KEY", raising=False)
    db_url = f"sqlite:///{tmp_path / 'shared.sqlite'}"
    a = create_app({"instance_path": tmp_path / "i1", "database_url": db_url})
    b = create_app({"instance_path": tmp_path / "i2", "database_url": db_url})  # another instance folder
    c = create_app({"instance_path": tmp_path / "i3"})  # another database: another deployment
    assert a.secret_key == b.secret_key != c.secret_key and len(a.secret_key) >= 32
    assert not (tmp_path / "i1" / "secret_key").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "secret_key").write_text("key-of-an-older-release\n")
    old = create_app({"instance_path": tmp_path / "old"})
    assert old.secret_key == "key-of-an-older-release"
    monkeypatch.setenv("SECRET_KEY", "from-env")
    d = create_app({"instance_path": tmp_path / "i1", "database_url": db_url})
    assert d.secret_key == "from-env"
    for x in (a, b, c, d, old):
        x.extensions["preflab.engine"].dispose()


@pytest.mark.parametrize("case", ["200", "404", "413", "401", "static"])
def test_security_headers_everywhere(client_as, case):
    """RELIABILITY 7: CSP, nosniff and frame denial on 200, 404 and 413 alike."""
    c = client_as()
    if case == "200":
        r = c.get("/")
    elif case == "404":
        r = c.get("/no/such/page")
    elif case == "413":
        r = c.post(
            "/api/pairs/x/label",
            data=b"x" * 400_000,
            content_type="application/json",
            headers={"X-CSRFToken": c.csrf},
        )
    elif case == "401":
        r = c.application.test_client().get("/api/runs")
    else:
        r = c.get("/static/label.js")
    assert r.status_code == {"200": 200, "404": 404, "413": 413, "401": 401, "static": 200}[case]
    csp = r.headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "media-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert r.headers["X-Content-Type-Options"] == "nosniff"
    assert r.headers["X-Frame-Options"] == "DENY"
    if case != "static" and case != "200":
        assert r.is_json and "error" in r.get_json()
    r.close()


def test_login_rate_limit(app, make_user, clock, auth_helpers):
    login, csrf_of = auth_helpers
    """RELIABILITY 8: the 6th bad login in a minute gets 429 — even with the right password."""
    acct = make_user("ann")
    c = app.test_client()
    c.get("/login")
    token = csrf_of(c)
    for _ in range(5):
        assert (
            c.post("/login", data={"username": "ann", "password": "bad", "csrf_token": token}).status_code
            == 401
        )
    r = c.post("/login", data={"username": "ann", "password": acct.password, "csrf_token": token})
    assert r.status_code == 429 and r.headers["X-Frame-Options"] == "DENY"
    clock.advance(61)
    assert (
        c.post("/login", data={"username": "ann", "password": acct.password, "csrf_token": token}).status_code
        == 302
    )


def test_passwords_are_hashed(app, make_user, engine):
    from sqlmodel import Session, select

    acct = make_user("ann")
    with Session(engine) as s:
        user = s.exec(select(Annotator).where(Annotator.name == "ann")).one()
    assert acct.password not in user.password_hash and user.password_hash.startswith(("scrypt:", "pbkdf2:"))


def test_imported_names_cannot_log_in(app, engine, auth_helpers):
    login, csrf_of = auth_helpers
    from sqlmodel import Session

    with Session(engine) as s:
        s.add(Annotator(name="ghost", password_hash=""))
        s.commit()
    c = app.test_client()
    c.get("/login")
    r = c.post("/login", data={"username": "ghost", "password": "", "csrf_token": csrf_of(c)})
    assert r.status_code == 401


def test_the_session_cookie_is_signed_again_at_most_every_refresh_interval(client_as):
    """The cookie is not re-signed on every response (its CPU), but a session in use still slides on."""
    import time

    from app.web.auth import SESSION_REFRESH_S

    c = client_as("annotator")
    c.get("/api/me/progress")  # the first request after login stamps the session
    r = c.get("/api/me/progress")
    assert r.status_code == 200 and "Set-Cookie" not in r.headers  # fresh: nothing to send
    with c.session_transaction() as sess:
        sess["t"] = int(time.time()) - SESSION_REFRESH_S - 1
    r = c.get("/api/me/progress")
    cookie = r.headers.get("Set-Cookie", "")
    assert cookie.startswith("preflab_session=") and "Expires=" in cookie  # re-signed, expiry moved on
    assert "Set-Cookie" not in c.get("/api/me/progress").headers
