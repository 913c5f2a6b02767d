"""Which torch device a run computes on: a config string, checked once, before any network is built."""

from __future__ import annotations

import re

import torch

DEVICES = ("cpu", "cuda", "cuda:N", "auto")


def resolve_device(spec: str) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (cuda when one is visible) as a torch device string;
    ValueError for anything else, or for a GPU this machine does not have."""
    if spec == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return spec
    m = re.fullmatch(r"cuda(?::(\d+))?", spec)
    if m is None:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {spec!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"device {spec!r} asked for, but torch sees no CUDA GPU here (use cpu or auto)")
    if m.group(1) is not None and int(m.group(1)) >= torch.cuda.device_count():
        raise ValueError(f"device {spec!r}: this machine has {torch.cuda.device_count()} GPU(s)")
    return spec
