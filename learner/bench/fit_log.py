"""The reward benchmark's journal: each finished fit appended to ``OUT/fits.jsonl``, so a sweep resumes.

A main-tier sweep takes hours; a sweep that is stopped (Ctrl-C, a crash, the end of a session) keeps
every fit it finished, and the same command again runs only the rest. The first line fingerprints
what the fits depend on (the pool's arrays or the JSONL file's bytes, the config, the teacher); a
journal whose fingerprint differs is refused, so rows made on another pool never mix into a table.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Hashable
from pathlib import Path

import numpy as np

from learner.bench.report import atomic_write_text

JOURNAL = "fits.jsonl"


def _plain(o: object) -> object:
    """numpy scalars as Python numbers for ``json``."""
    return o.item() if hasattr(o, "item") else str(o)


def fingerprint(arrays: list[np.ndarray] | None, file: str | Path | None, settings: dict) -> str:
    """SHA-256 over the data (arrays, or a file's bytes) and the JSON of ``settings``."""
    h = hashlib.sha256()
    for a in arrays or []:
        h.update(np.ascontiguousarray(a).tobytes())
    if file is not None:
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _records(lines: list[str]) -> dict[Hashable, dict]:
    """(labels, seed, method) -> result of each journal line after the fingerprint."""
    done: dict[Hashable, dict] = {}
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # the last line of a killed write: that fit runs again
            continue
        done[tuple(rec["key"])] = rec["result"]
    return done


class FitLog:
    """Append-only journal of finished fits in ``out/fits.jsonl``, keyed by (labels, seed, method)."""

    def __init__(self, out: str | Path, print_: str):
        """Opens (or starts) the journal; raises ``ValueError`` if it was written for another ``print_``."""
        self.path = Path(out) / JOURNAL
        self.done: dict[Hashable, dict] = {}
        if self.path.exists() and self.path.stat().st_size:
            lines = self.path.read_text().splitlines()
            head = json.loads(lines[0])
            if head.get("fingerprint") != print_:
                raise ValueError(f"{self.path} holds fits of another pool, config or teacher "
                                 "(fingerprints differ); move it away or use another --out")  # fmt: skip
            self.done = _records(lines[1:])
            self._rewrite(head)  # drops a torn last line before anything is appended after it
        else:
            self._rewrite({"fingerprint": print_})

    def _rewrite(self, head: dict) -> None:
        recs = [json.dumps({"key": list(k), "result": r}, default=_plain) for k, r in self.done.items()]
        atomic_write_text(self.path, "\n".join([json.dumps(head), *recs]) + "\n")

    def add(self, key: tuple, result: dict) -> None:
        """Record one finished fit, on disk before returning."""
        self.done[key] = result
        with open(self.path, "a") as f:
            f.write(json.dumps({"key": list(key), "result": result}, default=_plain) + "\n")
            f.flush()
            os.fsync(f.fileno())


def read_journal(out: str | Path) -> list[dict]:
    """The results of every fit journaled in ``out/fits.jsonl`` (none if there is no journal), unchecked:
    for reading another run's fits (a baseline), whose fingerprint is not this run's."""
    path = Path(out) / JOURNAL
    if not path.exists() or not path.stat().st_size:
        return []
    return list(_records(path.read_text().splitlines()[1:]).values())
