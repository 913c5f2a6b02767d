"""What a benchmark runner runs: a task ``(key, fn, args)``, and ``Shared`` for data many tasks use."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any

Task = tuple[Hashable, Callable[..., Any], tuple]


class Shared:
    """An argument many tasks share (a segment pool): a remote runner ships it once; local ones pass it on."""

    __slots__ = ("value",)

    def __init__(self, value: Any):
        self.value = value


def unwrap(args: tuple) -> tuple:
    """``args`` with every ``Shared`` replaced by its value (runners that share this host's memory)."""
    return tuple(a.value if isinstance(a, Shared) else a for a in args)
