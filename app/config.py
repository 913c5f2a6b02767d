"""Settings of the web app: one frozen dataclass read from the environment (or built by tests/CLI)."""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path


def utcnow() -> datetime:
    """The current time as an aware UTC datetime (sqlmodel's UTCDateTime columns require aware values)."""
    return datetime.now(timezone.utc)


def iso_z(ts: datetime) -> str:
    """``2026-12-12T10:00:00Z``: whole seconds, UTC, as the JSONL contract writes times."""
    if ts.tzinfo is None:
        ts = ts.replace(tzinfo=timezone.utc)
    return ts.astimezone(timezone.utc).replace(microsecond=0, tzinfo=None).isoformat() + "Z"


@dataclass(frozen=True)
class Settings:
    """Everything the Flask app needs; ``from_env`` reads the ``PREFLAB_*`` / standard variables."""

    instance_path: Path = Path("instance")
    """Folder for the default SQLite file, the generated secret key and media (``PREFLAB_INSTANCE``)."""
    database_url: str = ""
    """Any SQLAlchemy URL (``DATABASE_URL``); empty means ``sqlite:///<instance>/preflab.sqlite``."""
    media_dir: Path | None = None
    """Where rendered clips live (``MEDIA_DIR``); default ``<instance>/media``."""
    secret_key: str = ""
    """Session signing key (``SECRET_KEY``); empty means the deployment's key, generated once and kept in
    the database, so every web process of a deployment shares it (``app.store.shared``)."""
    lease_seconds: int = 300
    """How long a pair stays reserved for the annotator it was handed to (RELIABILITY 11)."""
    labels_wanted: int = 1
    """Default redundancy k: how many different annotators label each pair."""
    undo_seconds: int = 20
    """How long after answering an annotator may take the answer back."""
    clip_fps: int = 30
    """Frame rate reported for clips whose pair row does not say."""
    max_request_bytes: int = 256 * 1024
    """Body cap for ordinary requests (413 beyond)."""
    max_import_bytes: int = 64 * 1024 * 1024
    """Body cap for ``POST /import`` (413 beyond), also the CLI's file cap."""
    login_attempts: int = 5
    """Bad logins allowed per (client address, name) per ``login_window_seconds``; one more gets 429."""
    login_attempts_per_name: int = 20
    """Bad logins allowed per name from all addresses together per window (a spread-out guesser)."""
    login_window_seconds: int = 60
    """Sliding window of the login rate limit."""
    session_hours: int = 12
    """Lifetime of a login session."""
    secure_cookies: bool = False
    """Mark the session cookie Secure (set behind TLS: ``PREFLAB_SECURE_COOKIES=1``)."""
    hsts_seconds: int = 0
    """Send ``Strict-Transport-Security: max-age=N`` (``PREFLAB_HSTS_SECONDS``; only behind HTTPS, with
    ``secure_cookies``); 0 sends none."""
    trusted_proxies: tuple[str, ...] = ()
    """Reverse proxies whose ``X-Forwarded-For`` names the client (``PREFLAB_TRUSTED_PROXIES``: addresses or
    networks, comma-separated); empty: the TCP peer is the client."""
    max_running_runs: int = 4
    """Runs that may be running at once in the deployment, each a learner process
    (``PREFLAB_MAX_RUNNING_RUNS``); starting one more answers 409."""
    sqlite_busy_ms: int = 20_000
    """SQLite ``busy_timeout``: how long a writer waits for the lock before "database is locked"."""
    clock: Callable[[], datetime] = field(default=utcnow, compare=False)
    """Injectable clock (aware UTC) used for leases, undo windows and "today"."""

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides) -> Settings:
        """Build settings from environment variables; keyword ``overrides`` win."""
        env = os.environ if env is None else env
        values: dict = {}
        if "PREFLAB_INSTANCE" in env:
            values["instance_path"] = Path(env["PREFLAB_INSTANCE"])
        if env.get("DATABASE_URL"):
            values["database_url"] = env["DATABASE_URL"]
        if env.get("MEDIA_DIR"):
            values["media_dir"] = Path(env["MEDIA_DIR"])
        if env.get("SECRET_KEY"):
            values["secret_key"] = env["SECRET_KEY"]
        if env.get("PREFLAB_SECURE_COOKIES") in ("1", "true", "yes"):
            values["secure_cookies"] = True
        for name, var in (
            ("lease_seconds", "PREFLAB_LEASE_SECONDS"),
            ("labels_wanted", "PREFLAB_LABELS_WANTED"),
            ("hsts_seconds", "PREFLAB_HSTS_SECONDS"),
            ("max_running_runs", "PREFLAB_MAX_RUNNING_RUNS"),
        ):
            if env.get(var):
                values[name] = int(env[var])
        if env.get("PREFLAB_TRUSTED_PROXIES"):
            values["trusted_proxies"] = parse_networks(env["PREFLAB_TRUSTED_PROXIES"])
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def resolved(self) -> Settings:
        """Fill the derived defaults (database URL, media folder) and create the folders, private to this
        user (RELIABILITY 39). The secret key is the database's to give (``create_app``)."""
        inst = Path(self.instance_path).resolve()
        private_dir(inst)
        url = self.database_url or f"sqlite:///{inst / 'preflab.sqlite'}"
        media = Path(self.media_dir).resolve() if self.media_dir else inst / "media"
        private_dir(media)
        return replace(self, instance_path=inst, database_url=url, media_dir=media)


def parse_networks(text: str) -> tuple[str, ...]:
    """``"127.0.0.1, 10.0.0.0/8"`` -> normalised networks; a bad entry raises ValueError naming it."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            out.append(str(ipaddress.ip_network(part, strict=False)))
        except ValueError:
            raise ValueError(f"PREFLAB_TRUSTED_PROXIES: {part!r} is not an address or network") from None
    return tuple(out)


def private_dir(path: Path) -> None:
    """Create ``path`` (and its parents) with mode 0700 where it is new; an existing folder is left as it is."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)


def legacy_instance_secret(instance: Path) -> str | None:
    """The ``<instance>/secret_key`` file earlier releases wrote, if any: its key becomes the database's on
    the first start, so an upgrade logs nobody out."""
    path = Path(instance) / "secret_key"
    try:
        key = path.read_text().strip()
    except FileNotFoundError:
        return None
    return key or None
