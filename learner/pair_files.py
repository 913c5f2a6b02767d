"""Pairs files: segment pairs as ``preflab.pair/1`` JSON lines, with what rendering needs and an optional label.

A streaming, validating reader and an atomic writer for ``.jsonl`` / ``.jsonl.gz`` files (the schema is in
docs/pair-files.md). The reader holds one line at a time and yields records lazily; the first bad line raises
``PairFileError("FILE: line N: what is wrong")``: not JSON, a side missing, an array of the wrong shape for
the env, a non-finite number, a physics state that does not load into the env's simulator.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import tempfile
import zlib
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np

from learner.envs import ENVS, STATE_SPEC, Env, make_env

SCHEMA = "preflab.pair/1"
LABELS = ("left", "right", "equal", "skip")
SIDES = ("left", "right")
ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,200}$")
#: Longest line read (bytes): a 10,000-step quadruped pair is ~60 MB; past this a line is refused unread.
MAX_LINE_BYTES = 64 << 20
MAX_SEGMENT_LENGTH = 10_000
_F32_MAX = float(np.finfo(np.float32).max)
_GZIP_MAGIC = b"\x1f\x8b"
#: zlib level for .gz files: on a walker pairs file level 1 is ~10x faster than gzip's default 9 for a file
#: ~11 % larger (14.6 vs 13.1 MB per 30 MB of JSON); at 9, compression was 40 % of `pairs make`'s CPU time.
GZIP_LEVEL = 1


class PairFileError(ValueError):
    """A pairs file breaks the schema; the message is one line, ``FILE: line N: why`` (``line`` 0: the file)."""

    def __init__(self, path: str | Path, line: int, why: str):
        self.path, self.line, self.why = str(path), line, why
        super().__init__(f"{path}: line {line}: {why}" if line else f"{path}: {why}")


@dataclass(frozen=True)
class Side:
    """One segment of a pair."""

    observations: np.ndarray  # (H, obs_dim) float32
    actions: np.ndarray  # (H, act_dim) float32, the actions applied (already in [-1, 1])
    true_rewards: np.ndarray | None = None  # (H,) float32; never shown to a person
    states: np.ndarray | None = None  # (H, state_dim) float64: Env.physics_state() when observations[t] was seen
    scene: dict = field(default_factory=dict)  # Env.scene(): Meta-World's object / goal positions; {} for DMC


@dataclass(frozen=True)
class PairRecord:
    """One line of a pairs file."""

    pair_id: str
    env: str
    segment_length: int
    left: Side
    right: Side
    label: str | None = None  # left | right | equal | skip, or None in an unlabeled pairs file
    run_id: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # every other top-level key (source, meta, tags, ...)
    line: int = 0  # where it was read (1-based); 0 when made in memory

    @property
    def renderable(self) -> bool:
        """Whether both sides carry physics states."""
        return self.left.states is not None and self.right.states is not None


class EnvTable:
    """One env per name, made on first use (seed 0: only its model and sizes are used), for dims and checks."""

    def __init__(self):
        self._envs: dict[str, Env] = {}

    def __getitem__(self, name: str) -> Env:
        if name not in self._envs:
            self._envs[name] = make_env(name, seed=0)
        return self._envs[name]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


# ---- reading -------------------------------------------------------------------------------------


class _NonFinite(ValueError):
    """JSON's NaN / Infinity / -Infinity, which the schema forbids."""


def _reject_constant(name: str) -> float:
    raise _NonFinite(name)


def _array(side: dict, key: str, shape: tuple[int, ...], where: str, dtype=np.float32) -> np.ndarray:
    value = side.get(key)
    if not isinstance(value, list):
        raise ValueError(f"{where}.{key} must be a list")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}.{key} must be a rectangular list of numbers") from None
    if arr.shape != shape:
        raise ValueError(f"{where}.{key} has shape {list(arr.shape)}, expected {list(shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}.{key} holds a non-finite number")
    if dtype == np.float32 and (np.abs(arr) > _F32_MAX).any():
        raise ValueError(f"{where}.{key} holds a number beyond float32's range (±3.4e38)")
    return arr.astype(dtype)


def _side(obj: dict, name: str, h: int, env: Env) -> Side:
    if name not in obj:
        raise ValueError(f"the {name} side is missing")
    seg = obj[name]
    if not isinstance(seg, dict):
        raise ValueError(f"{name} must be an object")
    obs = _array(seg, "observations", (h, env.obs_dim), name)
    act = _array(seg, "actions", (h, env.act_dim), name)
    rew = _array(seg, "true_rewards", (h,), name) if "true_rewards" in seg else None
    states = _array(seg, "states", (h, env.state_dim), name, np.float64) if "states" in seg else None
    scene = seg.get("scene", {})
    if not isinstance(scene, dict):
        raise ValueError(f"{name}.scene must be an object")
    if states is not None and env.info.scene_bodies and not scene:
        raise ValueError(f"{name}.scene is missing: redrawing a Meta-World state needs its object and goal positions")
    return Side(obs, act, rew, states, scene)


def _load_check(side: Side, name: str, env: Env) -> None:
    """Set the side's scene and every state on the env's simulator; raise on the first that will not load."""
    try:
        env.load_scene(side.scene)
    except ValueError as exc:
        raise ValueError(f"{name}.{exc}") from None
    assert side.states is not None
    for t, state in enumerate(side.states):
        why = env.check_state(state)
        if why is not None:
            raise ValueError(f"{name}.states[{t}] does not load into the {env.name} simulator: {why}")


def parse_pair(text: str, envs: EnvTable, require_states: bool = False, check_physics: bool = True) -> PairRecord:
    """One line as a record; ``ValueError`` saying what is wrong (the caller adds the file and line)."""
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON ({exc.msg} at column {exc.colno})") from None
    except _NonFinite as exc:
        raise ValueError(f"{exc} at column {text.find(str(exc)) + 1} is not a finite number") from None
    except RecursionError:
        raise ValueError("nested too deeply to be a pair") from None
    if not isinstance(obj, dict):
        raise ValueError("must be a JSON object")
    if obj.get("schema") != SCHEMA:
        raise ValueError(f"schema must be {SCHEMA!r}")
    pair_id, run_id = obj.get("pair_id"), obj.get("run_id")
    if not isinstance(pair_id, str) or not ID_RE.match(pair_id):
        raise ValueError("pair_id must be 1-200 characters of letters, digits or _.:-")
    if run_id is not None and (not isinstance(run_id, str) or not ID_RE.match(run_id)):
        raise ValueError("run_id must be 1-200 characters of letters, digits or _.:-")
    name = obj.get("env")
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; one of {', '.join(ENVS)}")
    h = obj.get("segment_length")
    if not isinstance(h, int) or isinstance(h, bool) or not 1 <= h <= MAX_SEGMENT_LENGTH:
        raise ValueError(f"segment_length must be an integer in 1..{MAX_SEGMENT_LENGTH}")
    spec = obj.get("state_spec", STATE_SPEC)
    if spec != STATE_SPEC:
        raise ValueError(f"state_spec {spec!r} is not the one this version reads ({STATE_SPEC})")
    env = envs[name]
    left, right = (_side(obj, s, h, env) for s in SIDES)
    if (left.states is None) != (right.states is None):
        has, lacks = ("left", "right") if right.states is None else ("right", "left")
        raise ValueError(f"{has} carries states but {lacks} does not")
    if require_states and left.states is None:
        raise ValueError("left.states and right.states are missing (rendering needs each step's physics state)")
    label = obj.get("label")
    if label is not None and label not in LABELS:
        raise ValueError(f"label must be one of {', '.join(LABELS)}, or absent")
    tags = obj.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        raise ValueError("tags must be a list of strings")
    if not isinstance(obj.get("meta", {}), dict):
        raise ValueError("meta must be an object")
    if check_physics and left.states is not None:
        for s, side in zip(SIDES, (left, right)):
            _load_check(side, s, env)
    known = {"schema", "pair_id", "run_id", "env", "segment_length", "state_spec", "left", "right", "label"}
    extra = {k: v for k, v in obj.items() if k not in known}
    return PairRecord(pair_id, name, h, left, right, label, run_id, extra)


@contextmanager
def _open_bytes(path: Path) -> Iterator[IO[bytes]]:
    with open(path, "rb") as raw:
        gz = raw.read(2) == _GZIP_MAGIC  # sniffed, not trusted from the name
        raw.seek(0)
        if not gz:
            yield raw
            return
        with gzip.GzipFile(fileobj=raw, mode="rb") as f:
            yield f


def read_pair_file(path: str | Path, require_states: bool = False, check_physics: bool = True,
                   envs: EnvTable | None = None) -> Iterator[PairRecord]:  # fmt: skip
    """Yield the records of a ``.jsonl`` / ``.jsonl.gz`` file one at a time (blank lines skipped).

    Args:
        require_states: refuse lines without per-step states (what a file to be labeled needs).
        check_physics: set every state (and scene) on the env's simulator and refuse those that do not load.
        envs: the envs to check against (reused across files); by default a fresh table, closed at the end.
    """
    path = Path(path)
    own = envs is None
    table = EnvTable() if envs is None else envs
    n = 0
    try:
        with _open_bytes(path) as f:
            while True:
                n += 1
                try:
                    raw = f.readline(MAX_LINE_BYTES + 1)
                except (OSError, EOFError, zlib.error) as exc:
                    raise PairFileError(path, n, f"the gzip stream is corrupt or cut short ({exc})") from None
                if not raw:
                    return
                if len(raw) > MAX_LINE_BYTES:
                    raise PairFileError(path, n, f"longer than {MAX_LINE_BYTES >> 20} MiB")
                try:
                    text = raw.decode("utf-8")
                except UnicodeDecodeError:
                    raise PairFileError(path, n, "not UTF-8") from None
                if not text.strip():
                    continue
                try:
                    rec = parse_pair(text.rstrip("\r\n"), table, require_states, check_physics)
                except ValueError as exc:
                    raise PairFileError(path, n, str(exc)) from None
                yield replace(rec, line=n)
    finally:
        if own:
            table.close()


# ---- writing -------------------------------------------------------------------------------------


def _f32(arr: np.ndarray) -> str:
    """JSON of a float32 array with each number's shortest float32 spelling (exact, half json.dumps' size)."""
    arr = np.asarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("refusing to write a non-finite number")
    if arr.ndim == 1:
        return "[" + ",".join(map(str, arr)) + "]"
    return "[" + ",".join("[" + ",".join(map(str, row)) + "]" for row in arr) + "]"


def _f64(arr: np.ndarray) -> str:
    return json.dumps(np.asarray(arr, dtype=np.float64).tolist(), separators=(",", ":"), allow_nan=False)


def _side_json(side: Side) -> str:
    parts = [f'"actions":{_f32(side.actions)}', f'"observations":{_f32(side.observations)}']
    if side.scene:
        parts.append('"scene":' + json.dumps(side.scene, sort_keys=True, separators=(",", ":"), allow_nan=False))
    if side.states is not None:
        parts.append(f'"states":{_f64(side.states)}')
    if side.true_rewards is not None:
        parts.append(f'"true_rewards":{_f32(side.true_rewards)}')
    return "{" + ",".join(parts) + "}"


def encode_pair(rec: PairRecord) -> str:
    """One ``\\n``-terminated line: the header keys sorted, then ``left`` and ``right``."""
    head: dict[str, Any] = {**rec.extra, "schema": SCHEMA, "pair_id": rec.pair_id, "env": rec.env,
                            "segment_length": rec.segment_length}  # fmt: skip
    if rec.run_id is not None:
        head["run_id"] = rec.run_id
    if rec.label is not None:
        head["label"] = rec.label
    if rec.renderable:
        head["state_spec"] = STATE_SPEC
    text = json.dumps(head, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return f'{text[:-1]},"left":{_side_json(rec.left)},"right":{_side_json(rec.right)}}}\n'


def write_pair_file(path: str | Path, records: Iterable[PairRecord]) -> int:
    """Write ``records`` to ``path`` atomically (temp file in the same folder, fsync, rename); gzip when the
    name ends in ``.gz`` (no name or time in its header: the same records give the same bytes). Returns the
    count. Nothing is left behind if writing fails or is interrupted."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    n = 0
    try:
        with os.fdopen(fd, "wb") as raw:
            gz = None
            if path.name.endswith(".gz"):
                gz = gzip.GzipFile(filename="", mode="wb", fileobj=raw, compresslevel=GZIP_LEVEL, mtime=0)
            out = raw if gz is None else gz
            for rec in records:
                out.write(encode_pair(rec).encode("utf-8"))
                n += 1
            if gz is not None:
                gz.close()  # writes the gzip trailer; the file itself stays open for the fsync
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return n
