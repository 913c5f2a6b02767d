"""Teachers answer preference queries; ScriptedTeacher simulates B-Pref's irrational annotators.

B-Pref (Lee et al. 2021, ``reward_model.py::get_label``) models a teacher by five knobs: rationality
β (Bradley–Terry noise), myopia γ (recent steps weigh more), a mistake rate ε (flip the answer),
and skip / equal thresholds that are fractions of the average return of a segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import NamedTuple, Protocol

import numpy as np

from learner.types import EQUAL, SKIP, PairBatch


class Teacher(Protocol):
    """Anything that labels pairs: ``y = P[left ≻ right]`` per pair, NaN for a skipped pair."""

    def label(self, pairs: PairBatch) -> np.ndarray: ...


@dataclass(frozen=True)
class TeacherConfig:
    """B-Pref teacher parameters; the defaults give the oracle (B-Pref's ``teacher_*`` flags at 0/1/-1)."""

    teacher_beta: float = math.inf
    """Rationality β of P[left] = σ(β ΔR); inf = always the higher return (B-Pref ``teacher_beta=-1``)."""
    teacher_gamma: float = 1.0
    """Myopia γ: step t of H weighs γ^(H-1-t) (B-Pref ``teacher_gamma``; its myopic scripts use 0.9)."""
    teacher_eps_mistake: float = 0.0
    """Chance ε of flipping the answer (B-Pref ``teacher_eps_mistake``; mistake scripts use 0.1)."""
    teacher_eps_skip: float = 0.0
    """Skip when both returns are ≤ ε·margin (B-Pref ``teacher_eps_skip``; skip scripts use 0.1)."""
    teacher_eps_equal: float = 0.0
    """Answer 'equal' when |ΔR| < ε·margin (B-Pref ``teacher_eps_equal``; equal scripts use 0.1)."""


def segment_margin(episode_returns: np.ndarray, episode_length: int, segment_length: int) -> float:
    """B-Pref's threshold scale: mean true episode return × segment_length / episode_length.

    B-Pref takes the mean over the last 10 training episodes (``avg_train_true_return``).
    """
    return float(np.mean(episode_returns)) * segment_length / episode_length


class ScriptedTeacher:
    """Labels pairs from true rewards with B-Pref's stochastic / myopic / mistake / skip / equal rules."""

    def __init__(self, cfg: TeacherConfig, seed: int, margin: float | None = None):
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.margin = margin

    def set_margin(self, margin: float) -> None:
        """Set the average segment return the skip/equal thresholds scale (see :func:`segment_margin`)."""
        self.margin = float(margin)

    def thresholds(self, returns: np.ndarray) -> tuple[float, float]:
        """(skip, equal) thresholds: ε·margin, with margin = mean of ``returns`` when none was set.

        B-Pref uses ε·margin at its first session and, by a slip, ε²·margin later; we use ε·margin.
        """
        margin = float(np.mean(returns)) if self.margin is None else self.margin
        return self.cfg.teacher_eps_skip * margin, self.cfg.teacher_eps_equal * margin

    def label(self, pairs: PairBatch) -> np.ndarray:
        """``y`` ``(N,)`` float32: 1.0 left, 0.0 right, 0.5 equal, NaN skip."""
        cfg = self.cfg
        r_l = pairs.left.true_rewards.astype(np.float64)  # (N, H)
        r_r = pairs.right.true_rewards.astype(np.float64)  # (N, H)
        n, h = r_l.shape
        if n == 0:
            return np.zeros(0, np.float32)
        ret_l, ret_r = r_l.sum(1), r_r.sum(1)  # (N,)
        thr_skip, thr_equal = self.thresholds(np.concatenate([ret_l, ret_r]))
        # Myopia: the last step has weight 1, the first γ^(H-1), as B-Pref's repeated γ-scaling.
        w = cfg.teacher_gamma ** np.arange(h - 1, -1, -1, dtype=np.float64)  # (H,)
        delta = r_l @ w - r_r @ w  # (N,)
        # Both draws are made for every pair so one behaviour's knob never shifts another's randomness.
        u_choice, u_mistake = self.rng.random(n), self.rng.random(n)
        if math.isinf(cfg.teacher_beta):
            left = delta >= 0  # B-Pref: ties go to the first segment
        else:
            with np.errstate(over="ignore"):
                p_left = 1.0 / (1.0 + np.exp(-cfg.teacher_beta * delta))
            left = u_choice < p_left
        left ^= u_mistake < cfg.teacher_eps_mistake
        y = left.astype(np.float32)
        # Skip and equal only act at a positive threshold, as B-Pref's `teacher_thres_skip > 0`.
        y[np.abs(ret_l - ret_r) < thr_equal] = EQUAL
        if thr_skip > 0:
            y[np.maximum(ret_l, ret_r) <= thr_skip] = SKIP
        return y


class Behaviour(NamedTuple):
    """A named teacher: its config overrides and which ε field a bare ``eps=`` sets."""

    overrides: dict[str, float]
    eps_field: str | None = None


#: B-Pref's named teachers; defaults from its scripts (``scripts/*/{noisy,myopic,...}/run_PEBBLE.sh``).
BEHAVIOURS: dict[str, Behaviour] = {
    "oracle": Behaviour({}),
    "stochastic": Behaviour({"teacher_beta": 1.0}),
    "myopic": Behaviour({"teacher_gamma": 0.9}),
    "mistake": Behaviour({"teacher_eps_mistake": 0.1}, "teacher_eps_mistake"),
    "skip": Behaviour({"teacher_eps_skip": 0.1}, "teacher_eps_skip"),
    "equal": Behaviour({"teacher_eps_equal": 0.1}, "teacher_eps_equal"),
}


def parse_teacher_spec(spec: str) -> TeacherConfig:
    """``"name[:key=value,...]"`` -> TeacherConfig; keys: beta, gamma, eps, or any field name."""
    name, _, args = spec.strip().partition(":")
    if name not in BEHAVIOURS:
        raise ValueError(f"unknown teacher {name!r}; valid: {', '.join(sorted(BEHAVIOURS))}")
    behaviour = BEHAVIOURS[name]
    valid = {f.name for f in fields(TeacherConfig)}
    values = dict(behaviour.overrides)
    for item in filter(None, (a.strip() for a in args.split(","))):
        key, eq, raw = item.partition("=")
        key = key.strip()
        if key == "eps" and behaviour.eps_field:
            key = behaviour.eps_field
        elif not key.startswith("teacher_"):
            key = "teacher_" + key
        if not eq or key not in valid:
            raise ValueError(
                f"bad teacher option {item!r} in {spec!r}; use key=value with beta, gamma, "
                f"eps{' (not for ' + name + ')' if not behaviour.eps_field else ''} or {sorted(valid)}"
            )
        try:
            values[key] = float(raw)
        except ValueError:
            raise ValueError(f"teacher option {item!r}: {raw!r} is not a number") from None
    return replace(TeacherConfig(), **values)


def make_teacher(spec: str, seed: int) -> ScriptedTeacher:
    """A ScriptedTeacher from a spec such as ``"oracle"``, ``"mistake:eps=0.2"``, ``"myopic:gamma=0.9"``."""
    return ScriptedTeacher(parse_teacher_spec(spec), seed)


class QueryTeacher(Protocol):
    """A teacher that may answer later (a person): the loop posts queries and polls for answers."""

    def submit(self, pairs: PairBatch) -> list[str]:
        """Post queries without blocking; one query id per pair, in order."""
        ...

    def poll(self) -> list[tuple[str, float]]:
        """Answers ``(query id, y)`` that arrived since the last poll, each exactly once."""
        ...

    def fetch(self, query_ids: list[str]) -> PairBatch:
        """The arrays of queries the caller does not hold (posted just before a crash, say)."""
        ...

    # Optional: ``unanswered() -> int | None``, queries nobody has answered yet (None: the teacher
    # answers by itself), read by ``LoopConfig.ask_early``; ``withdrawn() -> list[str]``, queries whose
    # delivered answer no longer stands (each once): the loop drops it and waits for a new one.

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class Immediate:
    """Adapts a labelling ``Teacher`` to the QueryTeacher protocol: every query is answered at submit."""

    def __init__(self, teacher: Teacher):
        self.teacher = teacher
        self._answers: list[tuple[str, float]] = []
        self._next_id = 0

    def submit(self, pairs: PairBatch) -> list[str]:
        ids = [f"q{self._next_id + i}" for i in range(len(pairs))]
        self._next_id += len(pairs)
        self._answers += list(zip(ids, (float(v) for v in self.teacher.label(pairs))))
        return ids

    def poll(self) -> list[tuple[str, float]]:
        out, self._answers = self._answers, []
        return out

    def fetch(self, query_ids: list[str]) -> PairBatch:
        raise KeyError(f"an immediate teacher keeps no queries; unknown ids {query_ids[:3]}")

    def state_dict(self) -> dict:
        rng = getattr(self.teacher, "rng", None)
        margin = getattr(self.teacher, "margin", None)
        return {"next_id": self._next_id, "margin": margin, "rng": rng.bit_generator.state if rng is not None else None}

    def load_state_dict(self, state: dict) -> None:
        self._next_id = int(state["next_id"])
        if state.get("rng") is not None:
            self.teacher.rng.bit_generator.state = state["rng"]
        if state.get("margin") is not None:
            self.teacher.margin = state["margin"]


def as_query_teacher(teacher: Teacher | QueryTeacher) -> QueryTeacher:
    """``teacher`` itself if it speaks the query protocol, else wrapped in ``Immediate``."""
    return teacher if hasattr(teacher, "submit") else Immediate(teacher)  # type: ignore[return-value]
