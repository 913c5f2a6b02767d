"""Query selection: which candidate pairs to show the teacher (PEBBLE / B-Pref sampling schemes).

The caller draws a candidate pool (PEBBLE: ``large_batch`` = 10× the wanted number, uniformly from
the replay buffer); a sampler returns the indices of the ``n`` pairs to label.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from learner.types import PairBatch


class UncertaintyModel(Protocol):
    """What samplers need from a reward model (``RewardEnsemble`` provides it)."""

    def disagreement(self, pairs: PairBatch) -> np.ndarray: ...

    def entropy(self, pairs: PairBatch) -> np.ndarray: ...


Sampler = Callable[[PairBatch, int, UncertaintyModel | None, np.random.Generator], np.ndarray]

#: Query-selection schemes by name; add one with :func:`register`.
SAMPLERS: dict[str, Sampler] = {}


def register(name: str) -> Callable[[Sampler], Sampler]:
    """Decorator adding a sampler to :data:`SAMPLERS` under ``name``."""

    def deco(fn: Sampler) -> Sampler:
        SAMPLERS[name] = fn
        return fn

    return deco


def _top_n(score: np.ndarray, n: int) -> np.ndarray:
    # Stable sort of -score: ties keep candidate order, so selection is deterministic.
    return np.argsort(-score, kind="stable")[:n].astype(np.int64)


@register("uniform")
def uniform(candidates: PairBatch, n: int, model: UncertaintyModel | None, rng: np.random.Generator) -> np.ndarray:
    """``n`` distinct candidates drawn uniformly at random (B-Pref ``uniform_sampling``)."""
    return rng.choice(len(candidates), size=n, replace=False).astype(np.int64)


@register("disagreement")
def disagreement(candidates: PairBatch, n: int, model: UncertaintyModel | None, rng: np.random.Generator) -> np.ndarray:
    """Top-``n`` candidates by ensemble std of ``P[left ≻ right]`` (B-Pref ``disagreement_sampling``)."""
    if model is None:
        raise ValueError("disagreement sampling needs a reward model")
    return _top_n(model.disagreement(candidates), n)


@register("entropy")
def entropy(candidates: PairBatch, n: int, model: UncertaintyModel | None, rng: np.random.Generator) -> np.ndarray:
    """Top-``n`` candidates by entropy of the ensemble-mean ``P`` (B-Pref averages member entropies)."""
    if model is None:
        raise ValueError("entropy sampling needs a reward model")
    return _top_n(model.entropy(candidates), n)


def select_queries(
    scheme: str, candidates: PairBatch, n: int, model: UncertaintyModel | None, rng: np.random.Generator
) -> np.ndarray:
    """Indices ``(min(n, len(candidates)),)`` into ``candidates`` chosen by the sampler ``scheme``."""
    if scheme not in SAMPLERS:
        raise ValueError(f"unknown query scheme {scheme!r}; valid: {', '.join(sorted(SAMPLERS))}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return SAMPLERS[scheme](candidates, min(n, len(candidates)), model, rng)
