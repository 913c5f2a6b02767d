"""Metrics sinks: where the learner's records go (a JSONL file headless, SQL rows from the app).

A sink may also take the reward model's beliefs about the pairs it asked (``BeliefSink.write_beliefs``,
what the research view draws under each clip); the loop computes them only for a sink that has it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np


class MetricsSink(Protocol):
    """Receives one flat record (str → number/str) at a time."""

    def write(self, record: dict) -> None: ...


class Beliefs(NamedTuple):
    """What the reward model believes about N pairs after one fit, in the learner's order, on the steps a
    teacher judges (the centre H of each stored segment)."""

    pair_ids: list[str]  # the teacher's query id of each pair (a ``Pair`` id under the app)
    reward_mean: np.ndarray  # (N, 2, H) float32 ensemble-mean r̂ per step, [:, 0] left; the model's scale
    reward_std: np.ndarray  # (N, 2, H) float32 its std across members
    p_left: np.ndarray  # (N,) float32 ensemble-mean P[left ≻ right] = mean of σ(R_left − R_right)
    p_std: np.ndarray  # (N,) float32 std of that P across members (the disagreement query's score)
    fit: int  # the learner's fit count that made them (1: the first fit)
    env_step: int


class BeliefSink(Protocol):
    """Takes one fit's ``Beliefs`` (the app stores them per pair; nothing headless needs them)."""

    def write_beliefs(self, beliefs: Beliefs) -> None: ...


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


def nan_to_none(x: float) -> float | None:
    """None for NaN (JSON has no NaN), anything else as it is."""
    return None if isinstance(x, float) and math.isnan(x) else x


def jsonable(info: dict) -> dict:
    """Metric values as JSON-ready numbers and lists (numpy arrays and NaN included)."""
    out = {}
    for k, v in info.items():
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, (dict, list)) and k in ("iterations", "teacher_fit"):
            continue  # nested per-round detail stays out of the flat metrics stream
        out[k] = nan_to_none(v) if isinstance(v, float) else v
    return out
