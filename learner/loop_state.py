"""What a Learner's checkpoint holds, and putting it back (the file format is learner/checkpoint.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from learner.checkpoint import read_checkpoint, write_checkpoint
from learner.config import RunConfig
from learner.types import PairBatch, SegmentBatch, concat_pairs


class Learner(Protocol):
    """What a checkpoint saves and restores of a ``learner.loop.Learner`` (named here, not imported:
    the loop imports this module, so importing it back would make a circle)."""

    cfg: RunConfig
    agent: Any  # SAC
    reward_model: Any  # RewardEnsemble | None
    buffer: Any  # ReplayBuffer
    teacher: Any  # QueryTeacher
    oracle: Any  # ScriptedTeacher
    entropy_reward: Any  # StateEntropyReward
    env: Any
    rng: np.random.Generator
    labeled: PairBatch | None
    labels: np.ndarray
    pending: dict[str, PairBatch]
    step_count: int
    episode_return: float
    episode_success: bool
    last_eval_step: int
    obs: np.ndarray

_COUNTERS = ("step_count", "episode", "labels_asked", "labels_used", "sessions", "fits", "unfitted",
             "recent_returns", "last_accuracy", "timings")


def _pairs_to_arrays(prefix: str, pairs: PairBatch | None) -> dict[str, np.ndarray]:
    if pairs is None:
        return {}
    out = {}
    for side, seg in (("left", pairs.left), ("right", pairs.right)):
        for name, value in zip(SegmentBatch._fields, seg):
            if value is not None:
                out[f"{prefix}{side}.{name}"] = value
    return out


def _arrays_to_pairs(prefix: str, arrays: dict[str, np.ndarray]) -> PairBatch | None:
    if f"{prefix}left.obs" not in arrays:
        return None
    sides = [SegmentBatch(*(arrays.get(f"{prefix}{side}.{name}") for name in SegmentBatch._fields))
             for side in ("left", "right")]
    return PairBatch(*sides)


def save(learner: Learner, root: str | Path) -> Path:
    """Checkpoint ``learner`` into ``root`` (atomic; the newest ``checkpoint_keep`` are kept)."""
    nets = {"agent": learner.agent.state_dict(), "torch_rng": torch.get_rng_state()}
    if learner.reward_model is not None:
        nets["reward"] = learner.reward_model.state_dict()
    arrays = {f"buffer.{k}": np.asarray(v) for k, v in learner.buffer.state_dict().items()}
    arrays.update(_pairs_to_arrays("labeled.", learner.labeled))
    arrays["labels"] = learner.labels
    pending_ids = list(learner.pending)
    if pending_ids:
        arrays.update(_pairs_to_arrays("pending.", concat_pairs([learner.pending[q] for q in pending_ids])))
    state = {name: getattr(learner, name) for name in _COUNTERS}
    state.update({
        "pending_ids": pending_ids, "labeled_ids": list(learner.labeled_ids),
        "labels_withdrawn": learner.labels_withdrawn, "last_eval_step": learner.last_eval_step,
        "rng": learner.rng.bit_generator.state,
        "oracle_rng": learner.oracle.rng.bit_generator.state, "teacher": learner.teacher.state_dict(),
        "entropy_stats": vars(learner.entropy_reward.stats), "config": learner.cfg.as_dict(),
    })
    return write_checkpoint(root, learner.step_count, nets, arrays, _plain(state),
                            keep=learner.cfg.loop.checkpoint_keep)


def restore(learner: Learner, path: str | Path) -> None:
    """Load a checkpoint into a freshly built ``learner`` of the same config.

    The episode in progress at save time is not restored: the env starts a new episode, so only
    that episode's partial return is lost (its transitions are in the buffer).
    """
    nets, arrays, state = read_checkpoint(path)
    learner.agent.load_state_dict(nets["agent"])
    torch.set_rng_state(nets["torch_rng"])
    if learner.reward_model is not None:
        learner.reward_model.load_state_dict(nets["reward"])
    buffer = {k.removeprefix("buffer."): v for k, v in arrays.items() if k.startswith("buffer.")}
    learner.buffer.load_state_dict({k: (int(v) if v.ndim == 0 else v) for k, v in buffer.items()})
    learner.labeled = _arrays_to_pairs("labeled.", arrays)
    learner.labels = arrays["labels"].astype(np.float32)
    pending = _arrays_to_pairs("pending.", arrays)
    learner.pending = {qid: pending.take(np.array([i])) for i, qid in enumerate(state["pending_ids"])} \
        if pending is not None else {}
    for name in _COUNTERS:
        setattr(learner, name, state[name])
    # Checkpoints from before withdrawals existed: ids unknown, so nothing there can be withdrawn.
    learner.labeled_ids = list(state.get("labeled_ids", [""] * len(learner.labels)))
    learner.labels_withdrawn = int(state.get("labels_withdrawn", 0))
    learner.last_eval_step = int(state.get("last_eval_step", -1))  # older checkpoints: none recorded
    learner.last_accuracy = float("nan") if state["last_accuracy"] is None else state["last_accuracy"]
    learner.rng.bit_generator.state = state["rng"]
    learner.oracle.rng.bit_generator.state = state["oracle_rng"]
    learner.teacher.load_state_dict(state["teacher"])
    vars(learner.entropy_reward.stats).update(state["entropy_stats"])
    learner.episode_return, learner.episode_success = 0.0, False
    learner.obs = learner.env.reset()


def _plain(x):
    """JSON-ready copy: NaN → None, numpy scalars → Python numbers."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and x != x:
        return None
    return x
