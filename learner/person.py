"""What the loop does differently when a person answers: ask early, fit in the background, take back.

- ``first_ask``: ``LoopConfig.first_ask_step`` poses the first session from the random steps, so nobody
  waits through pre-training; ``next_ask_step``: when the next session comes (what the page says).
- ``queue_running_dry``: ``LoopConfig.ask_early`` posts the next session as soon as the teacher says few
  queries are left unanswered (``unanswered()``), instead of idling people until a session point.
- ``BackgroundFit``: ``LoopConfig.fit_in_background`` fits a copy of the reward ensemble in a thread, so the
  agent keeps stepping, polling and asking while a fit runs (a fit can take longer than a person needs to
  clear the queue); the copy replaces the model when it is done.
- ``take_back_withdrawn``: answers the teacher withdraws after delivery (``withdrawn()``) leave the
  labeled set and wait for a new answer (RELIABILITY 30).
"""

from __future__ import annotations

import copy
import threading
from typing import Any

import numpy as np

from learner.semi import train_reward

Learner = Any  # learner.loop.Learner, which imports this module (no import back: tests/test_layout.py)


def first_ask(learner: Learner) -> int:
    """The env step of the first session: ``first_ask_step`` once the buffer holds a segment per query
    of it (two per pair, end to end), else the end of pre-training."""
    lc = learner.cfg.loop
    if not lc.first_ask_step:
        return learner.learning_starts
    return min(learner.learning_starts, max(lc.first_ask_step, 2 * lc.queries_per_session * lc.segment_length))


def next_ask_step(learner: Learner) -> int | None:
    """The env step at which the next session's queries will be posted if nothing is outstanding
    (None once the budget is spent): what the labeling page tells a person who finds no pair."""
    lc = learner.cfg.loop
    if not learner.uses_feedback or learner.labels_asked >= lc.budget:
        return None
    s, starts = learner.step_count, learner.learning_starts
    if learner.sessions == 0 and first_ask(learner) < starts:
        return max(s, first_ask(learner))
    if s <= starts:
        return starts
    if lc.ask_early and learner.sessions:
        return s + (-s) % max(1, lc.ask_check_every)
    return s + (-(s - starts)) % lc.feedback_every


def queue_running_dry(learner: Learner, step: int) -> bool:
    """``ask_early``: after the first session, every ``ask_check_every`` steps, fewer than
    ``ask_early_below`` (and fewer than a session's worth) asked queries still wait for a person (a teacher
    that answers itself never does)."""
    lc = learner.cfg.loop
    if not lc.ask_early or learner.sessions == 0 or step % max(1, lc.ask_check_every):
        return False
    unanswered = getattr(learner.teacher, "unanswered", None)
    left = unanswered() if unanswered is not None else None
    # Never below a session's size, or a small session would be asked again at every check.
    return left is not None and left < min(lc.ask_early_below, lc.queries_per_session)


class BackgroundFit:
    """``train_reward`` on a deep copy of ``model`` in a daemon thread; every input is prepared (sampled)
    by the caller's thread first, so the loop's buffer and RNG are never touched from here."""

    def __init__(self, model, n_answers: int, *args, **kwargs):
        self.model = copy.deepcopy(model)
        self.n_answers = n_answers  # answers this fit covers: the loop's ``unfitted`` drops by this much
        self.n_labels = 0  # labels it trains on (set by the loop)
        self.unlabeled = None  # the unlabeled pairs it trains on (set by the loop: the pseudo-label sample's source)
        self.info: dict | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=args, kwargs=kwargs, name="reward-fit",
                                       daemon=True)  # fmt: skip
        self.thread.start()

    def _run(self, *args, **kwargs) -> None:
        try:
            self.info = train_reward(args[0], self.model, *args[1:], **kwargs)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the loop's thread by ``result``
            self.error = exc

    @property
    def done(self) -> bool:
        return not self.thread.is_alive()

    def result(self, wait: bool = False) -> dict | None:
        """The fit's info once done (None while running, unless ``wait``); raises what the fit raised."""
        if wait:
            self.thread.join()
        if not self.done:
            return None
        if self.error is not None:
            raise self.error
        return self.info


def take_back_withdrawn(learner: Learner) -> None:
    """Withdrawn answers leave the labeled set and wait for a new answer; the next fit goes without them,
    and the metrics say so (a ``withdrawn`` record, ``labels_withdrawn`` on every later fit)."""
    withdrawn = getattr(learner.teacher, "withdrawn", None)
    ids = set(withdrawn()) if withdrawn is not None else set()
    rows = [i for i, q in enumerate(learner.labeled_ids) if q in ids]
    if not rows:
        return
    assert learner.labeled is not None
    for i in rows:
        learner.pending[learner.labeled_ids[i]] = learner.labeled.take(np.array([i]))
    keep = np.setdiff1d(np.arange(len(learner.labels)), rows)
    learner.labeled = learner.labeled.take(keep) if len(keep) else None
    learner.labels = learner.labels[keep]
    learner.labeled_ids = [learner.labeled_ids[i] for i in keep]
    learner.labels_used -= len(rows)
    learner.labels_withdrawn += len(rows)
    learner.unfitted += len(rows)
    learner.sink.write({"event": "withdrawn", "env_step": learner.step_count, "withdrawn": len(rows),
                        "labels_withdrawn": learner.labels_withdrawn, "labels_used": learner.labels_used,
                        "outstanding": learner.outstanding})  # fmt: skip
