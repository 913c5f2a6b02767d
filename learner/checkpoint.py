"""Crash-safe checkpoints: a folder per checkpoint, written under a temporary name, then renamed.

Layout of ``DIR/ckpt-<env step>/``: ``nets.pt`` (SAC, reward ensemble, optimisers, torch RNG; loaded
with ``weights_only=True``), ``arrays.npz`` (replay buffer, labeled pairs, pending queries; no pickle)
and ``state.json`` (counters, numpy RNG, teacher cursor). A kill -9 mid-save leaves only a
``.tmp-*`` folder, which loading ignores, so the previous checkpoint stays the newest complete one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

PREFIX = "ckpt-"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_checkpoint(root: str | Path, step: int, nets: dict, arrays: dict[str, np.ndarray], state: dict,
                     keep: int = 3) -> Path:
    """Write one checkpoint atomically and prune all but the newest ``keep``; returns its folder."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{PREFIX}{step:012d}"
    tmp = root / f".tmp-{PREFIX}{step:012d}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    torch.save(nets, tmp / "nets.pt")
    with open(tmp / "arrays.npz", "wb") as f:
        np.savez(f, **arrays)
    (tmp / "state.json").write_text(json.dumps(state))
    for name in ("nets.pt", "arrays.npz", "state.json"):
        with open(tmp / name, "rb") as f:
            os.fsync(f.fileno())
    if final.exists():  # the same step saved twice (stop right after a periodic save)
        shutil.rmtree(final)
    os.replace(tmp, final)
    _fsync_dir(root)
    for old in list_checkpoints(root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(root: str | Path) -> list[Path]:
    """Complete checkpoints in ``root``, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX)
                  and (p / "state.json").is_file())


def read_checkpoint(path: str | Path) -> tuple[dict, dict[str, np.ndarray], dict]:
    """(nets, arrays, state) of one checkpoint folder."""
    path = Path(path)
    nets = torch.load(path / "nets.pt", map_location="cpu", weights_only=True)
    with np.load(path / "arrays.npz", allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    state = json.loads((path / "state.json").read_text())
    return nets, arrays, state


def latest_checkpoint(root: str | Path) -> Path | None:
    """The newest complete checkpoint, or None."""
    found = list_checkpoints(root)
    return found[-1] if found else None


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder: ``path`` itself, or the newest complete checkpoint inside it (a run's root)."""
    path = Path(path)
    if (path / "state.json").is_file() and (path / "nets.pt").is_file():
        return path
    found = latest_checkpoint(path)
    if found is None:
        raise FileNotFoundError(f"{path} is neither a checkpoint folder nor a folder holding one ({PREFIX}*)")
    return found


def read_nets_and_state(path: str | Path) -> tuple[dict, dict]:
    """(nets, state) of one checkpoint folder, leaving out its arrays (the replay buffer can be gigabytes)."""
    path = Path(path)
    nets = torch.load(path / "nets.pt", map_location="cpu", weights_only=True)
    return nets, json.loads((path / "state.json").read_text())
