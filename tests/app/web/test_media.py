"""Clips: served only from the media folder, Range → 206, traversal and symlinks → 404 (RELIABILITY 9)."""

from __future__ import annotations

import os

import pytest


@pytest.fixture
def media(app, add_pairs):
    add_pairs(1)  # copies a.mp4 / b.mp4 into the media folder
    return app.config["PREFLAB"].media_dir


def test_clip_served_with_range(client_as, media):
    c = client_as("researcher")  # the files' own names are for researchers; annotators' names: test_gate.py
    full = c.get("/media/a.mp4")
    assert full.status_code == 200 and full.mimetype == "video/mp4"
    size = len(full.data)
    full.close()
    part = c.get("/media/a.mp4", headers={"Range": "bytes=0-99"})
    assert part.status_code == 206 and len(part.data) == 100
    assert part.headers["Content-Range"] == f"bytes 0-99/{size}"
    assert part.headers["Accept-Ranges"] == "bytes"
    assert part.headers["Content-Security-Policy"].startswith("default-src 'self'")
    part.close()


def test_clip_needs_login(app, media):
    assert app.test_client().get("/media/a.mp4").status_code == 401


@pytest.mark.parametrize(
    "path",
    [
        "/media/../secret_key",
        "/media/%2e%2e/secret_key",
        "/media/%2e%2e%2fsecret_key",
        "/media/..%2Fsecret_key",
        "/media//etc/passwd",
        "/media/%2Fetc%2Fpasswd",
        "/media/.hidden.mp4",
        "/media/missing.mp4",
        "/media/link.mp4",
        "/media/sub",
    ],
)
def test_traversal_absolute_symlink_404(client_as, media, path, tmp_path):
    outside = tmp_path / "outside.mp4"
    outside.write_bytes(b"secret")
    os.symlink(outside, media / "link.mp4")
    (media / "sub").mkdir()
    (media / ".hidden.mp4").write_bytes(b"x")
    c = client_as()
    r = c.get(path)
    assert r.status_code == 404, path
    assert b"secret" not in r.data
    assert r.headers["X-Content-Type-Options"] == "nosniff"
    r.close()
