"""Blueprint: rendered clips from the media folder, with Range support (RELIABILITY 9); a clip another
host rendered is copied from the database first (``app.store.clips``).

Annotators reach clips only through names of their own: ``/media/pair/<pair id>/<slot><sig>.<ext>``, where
the slot is the side as shown to them (``a`` left, ``b`` right) and the signature is keyed by the app's
secret and the account. So a list of "the better clip is …" does not carry over from one person to the
next, a gold copy is not told from its original by its clip names, and nobody reads the learner's order
from a URL (RELIABILITY 32). The files' own names are for researchers only.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from pathlib import Path

from flask import Blueprint, abort, current_app, send_from_directory
from sqlalchemy import select

from app.store import clips, db
from app.store.models import Pair
from app.store.queries import shown_swapped
from app.web.auth import current_user

bp = Blueprint("media", __name__)

#: Names the render worker gives clips: flat, no leading dot, no separators.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,199}$")
TOKEN_RE = re.compile(r"^([ab])([0-9a-f]{24})\.(mp4|webm)$")
SLOTS = ("a", "b")  # as shown: left, right


def clip_token(secret: str, annotator_id: int, pair_id: str, slot: str, ext: str) -> str:
    """The file part of ``annotator_id``'s URL for the clip shown in ``slot`` of ``pair_id``."""
    sig = hmac.new(secret.encode(), f"clip:{annotator_id}:{pair_id}:{slot}".encode(), hashlib.sha256).hexdigest()
    return f"{slot}{sig[:24]}.{ext}"


def pair_clip_urls(secret: str, annotator_id: int, pair: Pair) -> dict[str, str | None]:
    """``left_url``, ``left_webm_url``, ``right_url``, ``right_webm_url`` of ``pair`` as shown to
    ``annotator_id`` (the side draw is ``shown_swapped``'s); None where the clip is missing."""
    swapped = shown_swapped(secret, annotator_id, pair.id)
    out: dict[str, str | None] = {}
    for shown, slot in zip(("left", "right"), SLOTS):
        side = ("right" if shown == "left" else "left") if swapped else shown
        for key, column, ext in (("url", f"{side}_clip", "mp4"), ("webm_url", f"{side}_clip_webm", "webm")):
            has = getattr(pair, column)
            out[f"{shown}_{key}"] = (f"/media/pair/{pair.id}/{clip_token(secret, annotator_id, pair.id, slot, ext)}"
                                     if has else None)  # fmt: skip
    return out


def media_path(media_dir: Path, name: str) -> Path | None:
    """The file ``name`` inside ``media_dir`` if it is a plain, non-symlinked file there; else None."""
    if not NAME_RE.match(name) or ".." in name:
        return None
    root = Path(os.path.realpath(media_dir))
    path = root / name
    if path.is_symlink() or not path.is_file():
        return None
    if Path(os.path.realpath(path)).parent != root:
        return None
    return path


@bp.get("/media/pair/<pair_id>/<token>")
def pair_clip(pair_id: str, token: str):
    """One clip of a pair under the name the server gave it for me (``pair_clip_urls``); 404 otherwise."""
    settings, user = current_app.config["PREFLAB"], current_user()
    m = TOKEN_RE.match(token)
    if m is None or user is None or user.id is None:
        abort(404, "no such clip")
    slot, ext = m[1], m[3]
    if not hmac.compare_digest(token, clip_token(settings.secret_key, user.id, pair_id, slot, ext)):
        abort(404, "no such clip")
    row = db.session().exec(select(Pair.left_clip, Pair.right_clip, Pair.left_clip_webm, Pair.right_clip_webm)
                            .where(Pair.id == pair_id)).first()  # fmt: skip
    if row is None:
        abort(404, "no such clip")
    shown_left = slot == "a"
    side = "left" if shown_left != shown_swapped(settings.secret_key, user.id, pair_id) else "right"
    name = {("left", "mp4"): row[0], ("right", "mp4"): row[1], ("left", "webm"): row[2],
            ("right", "webm"): row[3]}[(side, ext)]  # fmt: skip
    if not name:
        abort(404, "no such clip")
    return _send(settings.media_dir, name)


@bp.get("/media/<name>")
def clip(name: str):
    """One clip by its file name, for researchers; 404 for anything that is not a plain file the server put
    in the media folder."""
    user = current_user()
    if user is None or user.role != "researcher":
        abort(404, "no such clip")  # annotators use their own names (pair_clip): a 404 says nothing more
    return _send(current_app.config["PREFLAB"].media_dir, name)


def _send(media_dir: Path, name: str):
    if media_path(media_dir, name) is None:
        # Rendered on another host: copy it from the database into this host's folder, then serve it.
        if not NAME_RE.match(name) or ".." in name or clips.fetch_to(db.session(), media_dir, name) is None:
            abort(404, "no such clip")
        if media_path(media_dir, name) is None:
            abort(404, "no such clip")
    resp = send_from_directory(media_dir, name, conditional=True, max_age=3600)
    # Clips need a login: the browser may keep them, a shared cache must not (RELIABILITY 31).
    resp.cache_control.public = False
    resp.cache_control.private = True
    return resp
