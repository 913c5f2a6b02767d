"""Clips in the database, so any web process can serve what any render worker made (issue 13).

With a server database (PostgreSQL) the render worker stores each clip's bytes in ``clips`` in the
same transaction that marks the pair ready, so a ready pair always has both clips and no half clip is
ever served; a web process that lacks a clip in its own media folder copies it there from the
database (atomically) and serves the file as usual (Range requests included). SQLite means one host:
files only, nothing is duplicated.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from sqlalchemy import Engine
from sqlmodel import Session

from app.store.models import Clip


def clips_in_database(engine: Engine) -> bool:
    """Whether clips go into the database: on every server database, never on SQLite."""
    return engine.dialect.name != "sqlite"


def store(session: Session, media_dir: Path, names: list[str]) -> int:
    """Copy the named clip files into ``clips`` (an existing row is kept); returns how many were added."""
    added = 0
    for name in names:
        if session.get(Clip, name) is None:
            session.add(Clip(name=name, data=(Path(media_dir) / name).read_bytes()))
            added += 1
    session.flush()
    return added


def fetch_to(session: Session, media_dir: Path, name: str) -> Path | None:
    """Write clip ``name`` from the database into ``media_dir`` (temp file + rename); None if unknown."""
    clip = session.get(Clip, name)
    if clip is None:
        return None
    media_dir = Path(media_dir)
    media_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=media_dir)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(clip.data)
        os.replace(tmp, media_dir / name)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return media_dir / name
