"""The learner's metrics sink under the app: ``Metric`` rows, pseudo-label rounds and the run's counters.

Records (``learner.metrics.MetricsSink``) and what each writes, in one short transaction:

- ``episode``  -> a ``Metric`` row (return, success, labels used, reward accuracy); ``Run.env_steps``,
  ``Run.labels_used``.
- ``feedback`` -> a ``Metric`` row (reward accuracy at that label count); with ``confidence_hist`` a
  ``PseudoLabelRound`` (candidates, distinct pairs kept at τ, their accuracy against the true reward,
  the histogram); the run's counters.
- ``waiting``  -> ``Run.waiting_labels`` = ``outstanding`` (the research page's "waiting for N labels").
- ``withdrawn`` -> ``Run.labels_used`` and ``Run.labels_withdrawn`` (answers of an excluded annotator the
  learner had already been given and has now dropped, RELIABILITY 30).

Beside records, ``write_beliefs`` (``learner.metrics.BeliefSink``) stores a fit's beliefs per pair
(``app.store.beliefs``: ``PairBelief`` rows, the newest fits kept) and ``write_pseudo_labels``
(``learner.metrics.PseudoLabelSink``) a self-training fit's sample of ``pseudo_sample`` kept pseudo-labels
(``app.store.pseudo``: pairs the render workers render and no annotator is given).

Any record carrying ``outstanding`` updates ``waiting_labels``. Values are plain numbers: NaN becomes
NULL. The sink never raises on a busy database for long: ``db.transact`` retries "database is locked".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import datetime

from sqlalchemy import Engine, func, select, update
from sqlmodel import Session

from app.config import utcnow
from app.store import beliefs as belief_rows
from app.store import pseudo as pseudo_rows
from app.store.engine import transact
from app.store.models import Metric, PseudoLabelRound, Run
from learner.metrics import PSEUDO_SAMPLE, Beliefs, PseudoLabels

DEFAULT_THRESHOLD = 0.99  # learner.semi's default τ when a record does not say


def _num(x) -> float | None:
    """A finite float, or None for missing / NaN / inf."""
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class SQLSink:
    """``MetricsSink`` writing a run's learning curve and counters to the PrefLab database."""

    def __init__(
        self,
        engine: Engine,
        run_id: str,
        clock: Callable[[], datetime] = utcnow,
        threshold: float = DEFAULT_THRESHOLD,
        pseudo_sample: int = PSEUDO_SAMPLE,
    ):
        self.engine, self.run_id, self.clock, self.threshold = engine, run_id, clock, threshold
        self.pseudo_sample = pseudo_sample  # kept pseudo-labels per fit the research view gets (rendered each)

    def write(self, record: dict) -> None:
        """Store one record (see the module docstring)."""
        transact(self.engine, self._write, dict(record), self.clock())

    def write_beliefs(self, beliefs: Beliefs) -> None:
        """Store one fit's beliefs about the run's pairs (``app.store.beliefs.write_beliefs``)."""
        transact(self.engine, belief_rows.write_beliefs, self.run_id, beliefs, self.clock())

    def write_pseudo_labels(self, sample: PseudoLabels) -> None:
        """Store one fit's pseudo-label sample, its pairs queued for rendering (``app.store.pseudo``)."""
        blobs = pseudo_rows.payloads(sample)  # compressed outside the transaction
        transact(self.engine, pseudo_rows.write_pseudo_labels, self.run_id, sample, blobs, self.clock())

    def progress(
        self,
        env_steps: int,
        labels_used: int,
        waiting: int | None = None,
        schedule: tuple[int | None, float | None] | None = None,
    ) -> None:
        """Update the run's counters only (the learner process's heartbeat calls this); ``schedule`` is
        (the step of the next query session, env steps per second) for the labeling page's estimate."""
        values: dict = {
            "env_steps": int(env_steps),
            "labels_used": int(labels_used),
            "updated_at": self.clock(),
        }
        if waiting is not None:
            values["waiting_labels"] = int(waiting)
        if schedule is not None:
            values["next_ask_step"] = None if schedule[0] is None else int(schedule[0])
            values["steps_per_s"] = _num(schedule[1])
        transact(self.engine, lambda s: s.exec(update(Run).where(Run.id == self.run_id).values(**values)))

    def _write(self, s: Session, rec: dict, now: datetime) -> None:
        event = rec.get("event")
        step = int(rec.get("env_step", 0) or 0)
        run_values: dict = {"updated_at": now}
        if event in ("episode", "feedback", "eval"):
            s.add(
                Metric(
                    run_id=self.run_id,
                    kind="eval" if event == "eval" else "train",
                    env_step=step,
                    labels_used=int(rec.get("labels_used", 0) or 0),
                    # an evaluation's return is the mean over its episodes of the mean action (learner.evaluate)
                    episode_return=_num(rec.get("return" if event == "eval" else "episode_return")),
                    success=_num(rec.get("success")),
                    reward_accuracy=_num(rec.get("reward_accuracy")),
                    created_at=now,
                )
            )
            run_values.update(env_steps=step, labels_used=int(rec.get("labels_used", 0) or 0))
        # pebble reports an empty histogram: a round with no unlabeled candidates is not a round.
        if event == "feedback" and rec.get("confidence_hist") is not None and rec.get("pseudo_label_candidates"):
            last = s.exec(
                select(func.max(PseudoLabelRound.round)).where(PseudoLabelRound.run_id == self.run_id)
            ).scalar_one()
            s.add(
                PseudoLabelRound(
                    run_id=self.run_id,
                    round=(last or 0) + 1,
                    n_candidates=int(rec.get("pseudo_label_candidates", 0) or 0),
                    n_passed=int(rec.get("pseudo_labels", 0) or 0),
                    threshold=_num(rec.get("semi_threshold")) or self.threshold,
                    histogram={
                        "edges": [float(e) for e in rec.get("confidence_bins") or []],
                        "counts": [int(c) for c in rec["confidence_hist"]],
                    },
                    accuracy=_num(rec.get("pseudo_label_accuracy")),
                    env_step=step,
                    labels_used=int(rec.get("labels_used", 0) or 0),
                    created_at=now,
                )
            )
        if event == "withdrawn":
            run_values.update(labels_used=int(rec.get("labels_used", 0) or 0),
                              labels_withdrawn=int(rec.get("labels_withdrawn", 0) or 0))
        if "outstanding" in rec:
            run_values["waiting_labels"] = int(rec["outstanding"] or 0)
        if event == "waiting":
            run_values["env_steps"] = step
        s.exec(update(Run).where(Run.id == self.run_id).values(**run_values))
