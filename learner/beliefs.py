"""What the reward model believes about the asked pairs after a fit: per-step r̂ strips and P[left ≻ right].

``pair_beliefs`` is the pure part (a model and pairs in, arrays out); ``report_beliefs`` is what the loop
calls after every fit: it takes the labeled pairs and the pairs still waiting for an answer, cuts them to
the window the teacher judged, and hands one ``learner.metrics.Beliefs`` to the sink, if the sink takes
them (``BeliefSink``; headless sinks do not, and then nothing is computed). Only forward passes in
inference mode: no RNG is drawn, so a run is the same with or without a belief sink.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from learner.metrics import Beliefs
from learner.reward_model import RewardEnsemble, pair_tensor
from learner.types import PairBatch, concat_pairs

#: Pairs per forward chunk: bounds activation memory as ``RewardEnsemble.member_probs`` does.
CHUNK_PAIRS = 512

Learner = Any  # learner.loop.Learner, which imports this module (no import back: tests/test_layout.py)


@torch.inference_mode()
def pair_beliefs(model: RewardEnsemble, pairs: PairBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(reward_mean, reward_std, p_left, p_std)`` of ``pairs``: ``(N, 2, H)`` twice, ``(N,)`` twice.

    P is each member's ``σ(R_left − R_right)`` over all H steps, then its mean and std across members (as
    ``RewardEnsemble.accuracy`` and ``disagreement`` read it); stds are population stds (ddof 0).
    """
    seg = pair_tensor(pairs, model.device)  # (N, 2, H, D): obs and actions only, never the physics states
    n, h = seg.shape[0], seg.shape[2]
    out = (np.zeros((n, 2, h), np.float32), np.zeros((n, 2, h), np.float32), np.zeros(n, np.float32),
           np.zeros(n, np.float32))  # fmt: skip
    for i in range(0, n, CHUNK_PAIRS):
        r = model.pair_rewards(seg[i : i + CHUNK_PAIRS])  # (E, b, 2, H)
        ret = r.sum(-1)  # (E, b, 2)
        p = torch.sigmoid(ret[..., 0] - ret[..., 1])  # (E, b)
        j = slice(i, i + r.shape[1])
        out[0][j] = r.mean(0).cpu().numpy()
        out[1][j] = r.std(0, correction=0).cpu().numpy()
        out[2][j] = p.mean(0).cpu().numpy()
        out[3][j] = p.std(0, correction=0).cpu().numpy()
    return out


def asked_pairs(learner: Learner) -> tuple[list[str], list[PairBatch]]:
    """The ids and pairs the learner asked about: labeled ones, then those still waiting for an answer
    (rows without an id, from checkpoints older than ids, are left out)."""
    ids: list[str] = []
    batches: list[PairBatch] = []
    if learner.labeled is not None:
        named = np.flatnonzero([bool(q) for q in learner.labeled_ids])
        ids += [learner.labeled_ids[i] for i in named]
        batches.append(learner.labeled if len(named) == len(learner.labeled) else learner.labeled.take(named))
    if learner.pending:
        ids += list(learner.pending)
        batches.append(concat_pairs(list(learner.pending.values())))
    return ids, batches


def report_beliefs(learner: Learner) -> Beliefs | None:
    """After a fit: the model's beliefs about every asked pair, written to the sink if it takes them
    (``write_beliefs``); their cost goes into ``learner.timings`` (``beliefs``: computing, ``beliefs_write``:
    the sink). Returns what was written, None when nothing was."""
    write = getattr(learner.sink, "write_beliefs", None)
    if write is None or learner.reward_model is None:
        return None
    t0 = time.perf_counter()
    ids, batches = asked_pairs(learner)
    if not ids:
        return None
    margin = learner.cfg.loop.crop_margin
    parts = [pair_beliefs(learner.reward_model, b.window(margin)) for b in batches]
    mean, std, p, p_std = (np.concatenate([part[k] for part in parts]) for k in range(4))
    beliefs = Beliefs(ids, mean, std, p, p_std, fit=int(learner.fits), env_step=int(learner.step_count))
    t1 = time.perf_counter()
    write(beliefs)
    timings = learner.timings
    timings["beliefs"] = timings.get("beliefs", 0.0) + t1 - t0  # .get: checkpoints from before beliefs
    timings["beliefs_write"] = timings.get("beliefs_write", 0.0) + time.perf_counter() - t1
    return beliefs
