"""A throwaway PostgreSQL server from the machine's binaries (Debian's ``postgresql`` package), for the
load benchmark and the PostgreSQL tests: ``with temporary_postgres() as url: ...``."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PG_BIN = Path("/usr/lib/postgresql/15/bin")


def pg_binary(name: str) -> str | None:
    """``initdb`` / ``pg_ctl`` on PATH or in Debian's versioned folder; None when not installed."""
    return shutil.which(name) or (str(PG_BIN / name) if (PG_BIN / name).exists() else None)


@contextmanager
def temporary_postgres(fsync: bool = True, max_connections: int = 200) -> Iterator[str]:
    """Start a server on a free loopback port in a temp folder; yield its SQLAlchemy URL; stop and delete it.
    ``fsync`` off is for tests only: a benchmark keeps the durability a deployment has."""
    initdb, pg_ctl = pg_binary("initdb"), pg_binary("pg_ctl")
    if not (initdb and pg_ctl):
        raise RuntimeError("PostgreSQL binaries not found (apt-get install postgresql)")
    data = Path(tempfile.mkdtemp(prefix="preflab-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:  # postgres refuses to run as root
        shutil.chown(data, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subprocess.run([*as_user, initdb, "-D", str(data / "db"), "-A", "trust", "-U", "preflab"], check=True,
                   capture_output=True)  # fmt: skip
    opts = f"-p {port} -h 127.0.0.1 -k {data} -c max_connections={max_connections}"
    if not fsync:
        opts += " -c fsync=off"
    subprocess.run([*as_user, pg_ctl, "-D", str(data / "db"), "-o", opts, "-l", str(data / "log"), "-w", "start"],
                   check=True, capture_output=True)  # fmt: skip
    try:
        yield f"postgresql+psycopg://preflab@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_user, pg_ctl, "-D", str(data / "db"), "-m", "immediate", "stop"], capture_output=True)
        shutil.rmtree(data, ignore_errors=True)
