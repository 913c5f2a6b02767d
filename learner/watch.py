"""What the loop tells a sink that watches its fits (the research view), after every fit.

``report_fit`` hands over the model's beliefs about the asked pairs (``learner.beliefs``) and, after a fit
that pseudo-labels, a sample of the pseudo-labels it kept (``pseudo_label_sample``; self-training: its last
round's; pl, surf, fixmatch: those kept at least once, each with the P that last kept it): the pairs
with the physics states that render them, the teacher's soft label and confidence, the fitted model's P and
strips, and the simulator's own preference from true rewards. Each is computed only for a sink with the
method. The sample is drawn from a generator of its own (seed, fit), never the loop's, and the model is
only read: a run is the same with or without a watching sink.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from learner.beliefs import pair_beliefs, report_beliefs
from learner.metrics import PSEUDO_SAMPLE, PseudoLabels
from learner.reward_model import RewardEnsemble
from learner.self_training import KeptPseudoLabels
from learner.types import PairBatch
from learner.unlabeled import pair_truth

Learner = Any  # learner.loop.Learner, which imports this module (no import back: tests/test_layout.py)


def pseudo_label_sample(model: RewardEnsemble, kept: KeptPseudoLabels, unlabeled: PairBatch, n: int, margin: int,
                        rng: np.random.Generator, fit: int, env_step: int) -> PseudoLabels:  # fmt: skip
    """``n`` of the ``kept`` pseudo-labels (fewer if fewer were kept), drawn without replacement by ``rng``, in
    the unlabeled set's order, cut to the judged window ``[margin, S - margin)`` of ``unlabeled``'s segments."""
    pick = np.sort(rng.choice(len(kept.index), size=min(n, len(kept.index)), replace=False))
    pairs = unlabeled.take(kept.index[pick]).window(margin)  # (n pairs of H steps, states included)
    mean, std, p, p_std = pair_beliefs(model, pairs)  # (n, 2, H) twice, (n,) twice
    p_teacher = kept.p[pick].astype(np.float32)
    return PseudoLabels(pairs, p_teacher, np.maximum(p_teacher, 1 - p_teacher), p, p_std, mean, std,
                        pair_truth(pairs), len(kept.index), kept.candidates, kept.round, fit, env_step)  # fmt: skip


def report_pseudo_labels(learner: Learner, fit: dict, unlabeled: PairBatch | None) -> PseudoLabels | None:
    """After a fit: the sample of its kept pseudo-labels, written to the sink if it takes them
    (``write_pseudo_labels``); ``fit["pseudo_kept"]`` is popped either way (indices stay out of the records).
    Costs go into ``learner.timings`` (``pseudo_sample``, ``pseudo_sample_write``). Returns what was written."""
    kept = fit.pop("pseudo_kept", None)
    write = getattr(learner.sink, "write_pseudo_labels", None)
    n = int(getattr(learner.sink, "pseudo_sample", PSEUDO_SAMPLE))
    if write is None or kept is None or unlabeled is None or n <= 0 or not len(kept.index):
        return None
    t0 = time.perf_counter()
    rng = np.random.default_rng([learner.cfg.loop.seed, learner.fits])
    sample = pseudo_label_sample(learner.reward_model, kept, unlabeled, n, learner.cfg.loop.crop_margin, rng,
                                 int(learner.fits), int(learner.step_count))  # fmt: skip
    t1 = time.perf_counter()
    write(sample)
    timings = learner.timings
    timings["pseudo_sample"] = timings.get("pseudo_sample", 0.0) + t1 - t0  # .get: checkpoints from before it
    timings["pseudo_sample_write"] = timings.get("pseudo_sample_write", 0.0) + time.perf_counter() - t1
    return sample


def report_fit(learner: Learner, fit: dict, unlabeled: PairBatch | None) -> None:
    """Everything a watching sink gets after a fit on ``unlabeled`` (None: a method without unlabeled pairs)."""
    report_beliefs(learner)
    report_pseudo_labels(learner, fit, unlabeled)
