"""Metrics sinks: where the learner's records go (a JSONL file headless, SQL rows from the app).

A sink may also watch the fits (``learner.watch``): take the reward model's beliefs about the pairs it asked
(``BeliefSink.write_beliefs``, what the research view draws under each clip) and a sample of the pseudo-labels
a self-training fit kept (``PseudoLabelSink.write_pseudo_labels``, rendered for the research view); the loop
computes either only for a sink that has the method.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from learner.types import PairBatch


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


#: Pseudo-labels per fit a ``PseudoLabelSink`` gets unless it says how many it wants (``pseudo_sample``).
PSEUDO_SAMPLE = 20


class PseudoLabels(NamedTuple):
    """A sample of the pseudo-labels one self-training fit kept, in the learner's order, cut to the steps a
    teacher judges, with the physics states that render them (``learner.watch.pseudo_label_sample``)."""

    pairs: PairBatch  # N pairs of H steps, ``states`` included (clips); never shown to an annotator
    p_teacher: np.ndarray  # (N,) float32 the teacher's soft label P[left ≻ right], what the student trained on
    confidence: np.ndarray  # (N,) float32 max(P, 1 - P) of that label (kept: ≥ τ)
    p_student: np.ndarray  # (N,) float32 the fitted model's ensemble-mean P[left ≻ right]
    p_student_std: np.ndarray  # (N,) float32 its std across members
    reward_mean: np.ndarray  # (N, 2, H) float32 the fitted model's per-step r̂ (as ``Beliefs``)
    reward_std: np.ndarray  # (N, 2, H) float32
    truth: np.ndarray  # (N,) float32 the simulator's y from true rewards: 1 left, 0 right, NaN a tie
    kept: int  # pairs kept in that round (the sample is drawn from these)
    candidates: int  # unlabeled pairs the round's teacher labeled
    round: int  # the self-training round whose teacher made them (1: the first)
    fit: int  # the learner's fit count (as ``Beliefs.fit``)
    env_step: int


class PseudoLabelSink(Protocol):
    """Takes one fit's ``PseudoLabels``; ``pseudo_sample`` (optional, default :data:`PSEUDO_SAMPLE`) says how
    many it wants."""

    def write_pseudo_labels(self, sample: PseudoLabels) -> None: ...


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
        if k == "pseudo_kept" or (isinstance(v, (dict, list)) and k in ("iterations", "teacher_fit")):
            continue  # nested per-round detail and the kept pairs' indices stay out of the flat metrics stream
        out[k] = nan_to_none(v) if isinstance(v, float) else v
    return out
