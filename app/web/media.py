"""Blueprint: rendered clips from the media folder, with Range support (RELIABILITY 9); a clip another
host rendered is copied from the database first (``app.store.clips``)."""

from __future__ import annotations

import os
import re
from pathlib import Path

from flask import Blueprint, abort, current_app, send_from_directory

from app.store import clips, db

bp = Blueprint("media", __name__)

#: Names the render worker gives clips: flat, no leading dot, no separators.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,199}$")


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


@bp.get("/media/<name>")
def clip(name: str):
    """One clip; 404 for anything that is not a plain file the server put in the media folder."""
    media_dir = current_app.config["PREFLAB"].media_dir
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
