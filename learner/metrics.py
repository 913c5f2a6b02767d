"""Metrics sinks: where the learner's records go (a JSONL file headless, SQL rows from the app)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol


class MetricsSink(Protocol):
    """Receives one flat record (str → number/str) at a time."""

    def write(self, record: dict) -> None: ...


class NullSink:
    """Drops everything."""

    def write(self, record: dict) -> None:
        pass


class ListSink:
    """Keeps records in memory (tests, benchmarks)."""

    def __init__(self) -> None:
        self.records: list[dict] = []

    def write(self, record: dict) -> None:
        self.records.append(dict(record))


class JsonlSink:
    """Appends one JSON line per record and flushes, so a crash loses at most the line being written."""

    def __init__(self, path: str | Path, **fixed):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fixed = fixed  # e.g. seed and method, added to every record
        self._f = self.path.open("a", encoding="utf-8")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps({**self.fixed, **record}, sort_keys=True) + "\n")
        self._f.flush()

    def close(self) -> None:
        """Close the file."""
        self._f.close()
