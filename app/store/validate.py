"""Checking one JSONL line of the ``preflab.pair/1`` contract, without touching the database.

Observation / action sizes come from ``ENV_SPACES`` (a plain table, so the request path never imports
MuJoCo) or from a table the caller passes.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np

from app.store.models import CHOICES, LABEL_SOURCES

SCHEMA = "preflab.pair/1"
NAME_RE = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,200}$")
#: Deepest nesting of a line's ``meta`` (the learner writes 2 levels); deeper is a line error.
MAX_META_DEPTH = 32

#: env name -> (obs_dim, act_dim) of the flattened state observation the learner stores.
ENV_SPACES: dict[str, tuple[int, int]] = {
    "walker_walk": (24, 6),
    "quadruped_walk": (78, 12),
    "cheetah_run": (17, 6),
    "cartpole_swingup": (5, 1),
    "button-press": (39, 4),
    "window-open": (39, 4),
    "drawer-open": (39, 4),
    "door-open": (39, 4),
}
#: env name -> length of learner.envs' physics state (mj_getState, spec 1551), for a side's optional "states".
#: A pairs file's states are checked only for shape and finiteness here (no MuJoCo on the request path):
#: ``preflab pairs check`` loads them into the simulator (learner.pair_files, docs/pair-files.md).
STATE_DIMS: dict[str, int] = {
    "walker_walk": 19,
    "quadruped_walk": 58,
    "cheetah_run": 19,
    "cartpole_swingup": 5,
    "button-press": 28,
    "window-open": 28,
    "drawer-open": 28,
    "door-open": 28,
}


class LineError(ValueError):
    """What is wrong with one line (the caller adds the line number)."""


@dataclass
class Record:
    """One valid line, with its arrays as numpy."""

    line_no: int
    pair_id: str
    run_id: str
    env: str
    segment_length: int
    arrays: dict[str, np.ndarray]  # {left,right}_{obs,actions,true_rewards[,states]}; rewards may be (0,)
    label: str
    source: str
    annotator: str
    created_at: datetime
    response_ms: int | None = None
    swapped: bool | None = None
    excluded: bool = False
    tags: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    scene: dict[str, Any] | None = None  # {"left": scene, "right": scene} when a side has one (Meta-World)


def _reject_constant(name: str) -> float:
    raise LineError(f"{name} is not a finite number")


def _matrix(side: dict, key: str, rows: int, cols: int, where: str, dtype=np.float32) -> np.ndarray:
    value = side.get(key)
    if not isinstance(value, list):
        raise LineError(f"{where}.{key} must be a list")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise LineError(f"{where}.{key} must be a rectangular list of numbers") from exc
    want = (rows, cols) if cols >= 0 else (rows,)
    if arr.shape != want:
        raise LineError(f"{where}.{key} has shape {list(arr.shape)}, expected {list(want)}")
    if not np.isfinite(arr).all():
        raise LineError(f"{where}.{key} holds a non-finite number")
    if dtype == np.float32 and (np.abs(arr) > np.finfo(np.float32).max).any():  # 1e39 would become inf
        raise LineError(f"{where}.{key} holds a number beyond float32's range (±3.4e38)")
    return arr.astype(dtype)


def _timestamp(value: Any) -> datetime:
    if not isinstance(value, str):
        raise LineError("created_at must be an ISO 8601 string")
    try:
        ts = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError as exc:
        raise LineError(f"created_at {value!r} is not ISO 8601") from exc
    if ts.tzinfo is None:
        raise LineError("created_at needs a time zone (e.g. a trailing Z)")
    ts = ts.astimezone(timezone.utc)
    return ts


def parse_line(text: str, line_no: int, spaces: dict[str, tuple[int, int]] | None = None) -> Record:
    """Parse and check one line; raise ``LineError`` saying what is wrong."""
    spaces = ENV_SPACES if spaces is None else spaces
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise LineError(f"not JSON ({exc.msg} at column {exc.colno})") from exc
    except RecursionError:
        raise LineError("nested too deeply to be a pair") from None
    if not isinstance(obj, dict):
        raise LineError("must be a JSON object")
    if obj.get("schema") != SCHEMA:
        raise LineError(f"schema must be {SCHEMA!r}")
    for key, pattern in (("pair_id", ID_RE), ("run_id", ID_RE)):
        if not isinstance(obj.get(key), str) or not pattern.match(obj[key]):
            raise LineError(f"{key} must be 1-200 characters of letters, digits or _.:-")
    env = obj.get("env")
    if env not in spaces:
        raise LineError(f"unknown env {env!r}")
    obs_dim, act_dim = spaces[env]
    h = obj.get("segment_length")
    if not isinstance(h, int) or isinstance(h, bool) or not 1 <= h <= 10_000:
        raise LineError("segment_length must be a positive integer")
    arrays: dict[str, np.ndarray] = {}
    scenes: dict[str, Any] = {}
    for side in ("left", "right"):
        seg = obj.get(side)
        if not isinstance(seg, dict):
            raise LineError(f"{side} must be an object")
        arrays[f"{side}_obs"] = _matrix(seg, "observations", h, obs_dim, side)
        arrays[f"{side}_actions"] = _matrix(seg, "actions", h, act_dim, side)
        if "true_rewards" in seg:
            arrays[f"{side}_true_rewards"] = _matrix(seg, "true_rewards", h, -1, side)
        else:
            arrays[f"{side}_true_rewards"] = np.zeros((0,), np.float32)
        if "states" in seg and env in STATE_DIMS:  # stored exactly, so an imported pair can be rendered
            arrays[f"{side}_states"] = _matrix(seg, "states", h, STATE_DIMS[env], side, np.float64)
        scene = seg.get("scene", {})
        if not isinstance(scene, dict) or not finite_json(scene, 4):
            raise LineError(f"{side}.scene must be an object of finite numbers")
        if scene:
            scenes[side] = scene
    if ("left_states" in arrays) != ("right_states" in arrays):
        raise LineError("states must come on both sides or on neither")
    if obj.get("label") not in CHOICES:
        raise LineError(f"label must be one of {', '.join(CHOICES)}")
    if obj.get("source") not in LABEL_SOURCES:
        raise LineError(f"source must be one of {', '.join(LABEL_SOURCES)}")
    who = obj.get("annotator")
    if not isinstance(who, str) or not who or len(who) > 200:
        raise LineError("annotator must be a non-empty string")
    if obj["source"] == "human" and not NAME_RE.match(who):
        raise LineError("a human annotator's name must be 1-64 letters, digits or _.@-")
    rms = obj.get("response_ms")
    if rms is not None and (not isinstance(rms, int) or isinstance(rms, bool) or rms < 0):
        raise LineError("response_ms must be a non-negative integer")
    swapped = obj.get("swapped")
    if swapped is not None and not isinstance(swapped, bool):
        raise LineError("swapped must be true or false")
    excluded = obj.get("excluded", False)
    if not isinstance(excluded, bool):
        raise LineError("excluded must be true or false")
    tags = obj.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        raise LineError("tags must be a list of strings")
    meta = obj.get("meta", {})
    if not isinstance(meta, dict) or not finite_json(meta):
        raise LineError(f"meta must be an object of finite values, nested at most {MAX_META_DEPTH} deep")
    return Record(
        line_no=line_no,
        pair_id=obj["pair_id"],
        run_id=obj["run_id"],
        env=env,
        segment_length=h,
        arrays=arrays,
        label=obj["label"],
        source=obj["source"],
        annotator=who,
        created_at=_timestamp(obj.get("created_at")),
        response_ms=rms,
        swapped=swapped,
        excluded=excluded,
        tags=tags,
        meta=meta,
        scene={side: scenes.get(side, {}) for side in ("left", "right")} if scenes else None,
    )


def finite_json(value: Any, max_depth: int = MAX_META_DEPTH) -> bool:
    """True when ``value`` (from JSON) holds no NaN/inf floats anywhere and nests at most ``max_depth``
    containers deep. Iterative: a hostile file cannot make it recurse (RELIABILITY 37)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, float) and not math.isfinite(item):
            return False
        if isinstance(item, dict | list):
            if depth > max_depth:
                return False
            stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return True
