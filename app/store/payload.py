"""The arrays of one segment pair as stored in SQL: a compressed ``.npz`` blob.

Keys: ``{left,right}_{obs,actions,true_rewards,states}`` with shapes (H, obs_dim), (H, act_dim), (H,),
(H, state_dim). ``states`` are MuJoCo physics states that the render worker replays.
"""

from __future__ import annotations

import io

import numpy as np

from learner.types import PairBatch

SIDES = ("left", "right")
FIELDS = ("obs", "actions", "true_rewards", "states")


def encode_payload(arrays: dict[str, np.ndarray]) -> bytes:
    """Pack a pair's arrays (every ``side_field`` key above) into bytes."""
    missing = [f"{s}_{f}" for s in SIDES for f in FIELDS if f"{s}_{f}" not in arrays]
    if missing:
        raise KeyError(f"pair payload lacks {', '.join(missing)}")
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(arrays[k]) for k in (f"{s}_{f}" for s in SIDES for f in FIELDS)})
    return buf.getvalue()


def decode_payload(blob: bytes) -> dict[str, np.ndarray]:
    """Unpack bytes made by ``encode_payload``; never unpickles."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def pair_arrays(pairs: PairBatch, i: int) -> dict[str, np.ndarray]:
    """The payload arrays of the learner's pair ``i`` (the keys above; no states: an empty ``(H, 0)``)."""
    out: dict[str, np.ndarray] = {}
    for side, seg in (("left", pairs.left), ("right", pairs.right)):
        out[f"{side}_obs"] = np.asarray(seg.obs[i], np.float32)
        out[f"{side}_actions"] = np.asarray(seg.actions[i], np.float32)
        out[f"{side}_true_rewards"] = np.asarray(seg.true_rewards[i], np.float32)
        states = seg.states[i] if seg.states is not None else np.zeros((seg.obs.shape[1], 0))
        out[f"{side}_states"] = np.asarray(states, np.float64)
    return out
