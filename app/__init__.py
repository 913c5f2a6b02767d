"""PrefLab's web side: ``create_app`` builds the Flask app (blueprints, database, security headers)."""

from __future__ import annotations

from dataclasses import replace
from datetime import timedelta
from pathlib import Path

from flask import Flask, jsonify, render_template, request
from werkzeug.exceptions import HTTPException

from app.config import Settings, utcnow

ROOT = Path(__file__).resolve().parent.parent

CSP = (
    "default-src 'self'; media-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
    "object-src 'none'; base-uri 'self'; form-action 'self'; frame-ancestors 'none'"
)


def create_app(settings: Settings | dict | None = None) -> Flask:
    """The app for ``settings`` (a ``Settings``, a dict of overrides, or None: from the environment)."""
    if not isinstance(settings, Settings):
        settings = Settings.from_env(**(settings or {}))
    settings = settings.resolved()
    app = Flask(
        __name__,
        instance_path=str(settings.instance_path),
        template_folder=str(ROOT / "templates"),
        static_folder=str(ROOT / "static"),
    )
    app.config.update(
        PREFLAB=settings,
        SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Lax",
        SESSION_COOKIE_SECURE=settings.secure_cookies,
        SESSION_COOKIE_NAME="preflab_session",
        SESSION_REFRESH_EACH_REQUEST=False,  # auth.SESSION_REFRESH_S bounds how stale the expiry gets
        PERMANENT_SESSION_LIFETIME=timedelta(hours=settings.session_hours),
        MAX_CONTENT_LENGTH=settings.max_request_bytes,
        MAX_FORM_MEMORY_SIZE=settings.max_request_bytes,
    )

    from app.store import db
    from app.web import annotate, auth, campaigns, media, research, review

    db.init_app(app, settings.database_url, settings.sqlite_busy_ms)
    engine = app.extensions["preflab.engine"]
    if settings.clock is utcnow:  # not a test's clock: on a server database, the server's time
        from app.store.engine import database_clock

        settings = replace(settings, clock=database_clock(engine, utcnow))
    if not settings.secret_key:  # one key for every web process of the deployment (RELIABILITY 33)
        from app.config import legacy_instance_secret
        from app.store.shared import shared_secret

        legacy = legacy_instance_secret(settings.instance_path) if engine.dialect.name == "sqlite" else None
        settings = replace(settings, secret_key=shared_secret(engine, legacy))
    app.config.update(PREFLAB=settings, SECRET_KEY=settings.secret_key)

    @app.before_request
    def _body_caps():
        if request.endpoint in ("research.import_", "campaigns.upload"):
            request.max_content_length = app.config["PREFLAB"].max_import_bytes

    app.before_request(auth.guard)
    app.context_processor(lambda: {"csrf_token": auth.csrf_token, "current_user": auth.current_user})
    for bp in (auth.bp, annotate.bp, research.bp, review.bp, media.bp, campaigns.bp):
        app.register_blueprint(bp)

    if settings.trusted_proxies:
        from app.web.proxy import TrustedProxies

        app.wsgi_app = TrustedProxies(app.wsgi_app, settings.trusted_proxies)  # type: ignore[method-assign]

    @app.get("/healthz")
    def healthz():
        return jsonify({"ok": True})

    @app.errorhandler(HTTPException)
    def _error(exc: HTTPException):
        message = exc.description or exc.name
        # A person who opens a page gets a page (e.g. an annotator on /research); scripts get JSON.
        wants_page = request.method == "GET" and not request.path.startswith(("/api/", "/media/", "/export"))
        prefers_html = request.accept_mimetypes.best_match(["application/json", "text/html"]) == "text/html"
        if wants_page and prefers_html and exc.code in (403, 404):
            return render_template("error.html", code=exc.code, name=exc.name, message=message), exc.code
        return jsonify({"error": message}), exc.code

    @app.after_request
    def _security_headers(resp):
        resp.headers.setdefault("Content-Security-Policy", CSP)
        resp.headers["X-Content-Type-Options"] = "nosniff"
        resp.headers["X-Frame-Options"] = "DENY"
        resp.headers["Referrer-Policy"] = "same-origin"
        if settings.hsts_seconds > 0:
            resp.headers["Strict-Transport-Security"] = f"max-age={settings.hsts_seconds}"
        if request.path.startswith("/api/") or request.endpoint in ("auth.login", "research.export"):
            resp.headers.setdefault("Cache-Control", "private, no-store")
        if resp.mimetype == "text/html":  # pages carry the CSRF token and a person's data (RELIABILITY 40)
            resp.headers["Cache-Control"] = "private, no-store"
        return resp

    return app
