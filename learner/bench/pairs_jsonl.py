"""Read segment pairs that carry ``true_rewards`` from a JSONL file (the DESIGN.md contract).

A small, learner-side reader (the learner never imports ``app``): every line is checked — JSON, both
sides with ``observations``, ``actions`` and ``true_rewards`` of one length, the same dims on every
line, finite numbers — and the first bad line raises ``ValueError("FILE:LINE: why")``.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np

from learner.types import PairBatch, SegmentBatch

TRAP_TAG = "trap"


class PairFileError(ValueError):
    """A line of a pairs file breaks the contract; the message starts with ``FILE:LINE:``."""


def _side(record: dict, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    side = record.get(name)
    if not isinstance(side, dict):
        raise ValueError(f"'{name}' must be an object")
    out = []
    for key in ("observations", "actions", "true_rewards"):
        if key not in side:
            raise ValueError(f"'{name}.{key}' is missing (the benchmark needs true rewards)")
        try:
            arr = np.asarray(side[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"'{name}.{key}' is not a rectangular array of numbers") from None
        want = 1 if key == "true_rewards" else 2
        if arr.ndim != want:
            raise ValueError(f"'{name}.{key}' must have {want} dimension(s), has {arr.ndim}")
        if not np.isfinite(arr).all():
            raise ValueError(f"'{name}.{key}' holds a non-finite number")
        out.append(arr)
    obs, act, rew = out
    if not len(obs) == len(act) == len(rew):
        raise ValueError(f"'{name}': observations, actions and true_rewards differ in length "
                         f"({len(obs)}, {len(act)}, {len(rew)})")  # fmt: skip
    return obs, act, rew


def read_pairs(path: str | Path) -> tuple[PairBatch, np.ndarray, str | None]:
    """``(pairs, is_trap (N,) bool, env name or None)`` from a ``.jsonl`` or ``.jsonl.gz`` file."""
    path = Path(path)
    opener = gzip.open if path.name.endswith(".gz") else open
    sides: dict[str, list[list[np.ndarray]]] = {"left": [[], [], []], "right": [[], [], []]}
    trap: list[bool] = []
    env: str | None = None
    shape: tuple[int, int, int] | None = None
    with opener(path, "rt", encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                try:
                    record = json.loads(line, parse_constant=lambda c: math.nan)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"not JSON ({exc.msg})") from None
                if not isinstance(record, dict):
                    raise ValueError("a line must be a JSON object")
                got = {name: _side(record, name) for name in sides}
                here = (len(got["left"][0]), got["left"][0].shape[1], got["left"][1].shape[1])
                right = (len(got["right"][0]), got["right"][0].shape[1], got["right"][1].shape[1])
                if here != right:
                    raise ValueError(f"left (H, obs, act) = {here} but right = {right}")
                seg_len = record.get("segment_length")
                if seg_len is not None and seg_len != here[0]:
                    raise ValueError(f"segments have {here[0]} steps but segment_length is {seg_len}")
                if shape is not None and here != shape:
                    raise ValueError(f"(H, obs, act) = {here} differs from earlier lines' {shape}")
                tags = record.get("tags", [])
                if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
                    raise ValueError("'tags' must be a list of strings")
            except ValueError as exc:
                raise PairFileError(f"{path}:{lineno}: {exc}") from None
            shape = here
            env = env or record.get("env")
            for name, arrays in got.items():
                for store, arr in zip(sides[name], arrays, strict=True):
                    store.append(arr)
            trap.append(TRAP_TAG in tags)
    if not trap:
        raise PairFileError(f"{path}: no pairs in the file")

    def batch(name: str) -> SegmentBatch:
        obs, act, rew = (np.stack(a).astype(np.float32) for a in sides[name])
        return SegmentBatch(obs, act, rew, np.arange(len(obs), dtype=np.int64))

    return PairBatch(batch("left"), batch("right")), np.asarray(trap, bool), env


def write_pairs(path: str | Path, pairs: PairBatch, trap: np.ndarray | None = None, env: str = "") -> None:
    """Write ``pairs`` as contract lines with oracle labels (for tests and for exporting a pool)."""
    path = Path(path)
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "wt", encoding="utf-8") as f:
        for i in range(len(pairs)):
            l_ret, r_ret = pairs.left.true_rewards[i].sum(), pairs.right.true_rewards[i].sum()
            rec = {
                "schema": "preflab.pair/1", "pair_id": f"p{i}", "run_id": "bench", "env": env,
                "segment_length": int(pairs.left.obs.shape[1]),
                **{name: {"observations": seg.obs[i].tolist(), "actions": seg.actions[i].tolist(),
                          "true_rewards": seg.true_rewards[i].tolist()}
                   for name, seg in (("left", pairs.left), ("right", pairs.right))},
                "label": "left" if l_ret >= r_ret else "right", "source": "oracle", "annotator": "oracle",
                "created_at": "2026-01-01T00:00:00Z",
                "tags": [TRAP_TAG] if trap is not None and trap[i] else [],
            }  # fmt: skip
            f.write(json.dumps(rec) + "\n")
