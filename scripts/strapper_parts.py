"""Which of STRAPPER's parts costs it accuracy: a one-off diagnostic on a validation pool (pool seed 1).

STRAPPER differs from Noisy Student in two parts: its teacher pseudo-labels augmented pairs, and its
student's loss carries the peer term (α). This runs the 2 × 2 of those parts (with pebble, ns and
strapper) on the same seeds, so each part's cost is a paired difference:

    python scripts/strapper_parts.py button-press bench-out/strapper-parts-button-press

Variants (not methods of the product, so they live here): ``strap_a0`` strapper without the peer term;
``strap_clean`` its teacher labels un-augmented pairs (as ns's does), peer term kept; ``strap_clean_a0``
both, i.e. ns without amplitude noise. Results in docs/benchmarks.md ("What costs strapper").
"""

from __future__ import annotations

import sys
from dataclasses import replace

from learner import semi
from learner.self_training import self_train


def _variant(teacher_aug: bool, alpha: float | None):
    def run(model, data, cfg, rng) -> dict:
        a = cfg.semi_peer_alpha if alpha is None else alpha
        return self_train(model, data, cfg, rng, teacher_aug=teacher_aug, student_amp=False, alpha=a)

    return run


VARIANTS = {
    "strap_a0": _variant(True, 0.0),
    "strap_clean": _variant(False, None),
    "strap_clean_a0": _variant(False, 0.0),
}
# Spawned benchmark workers import this module before their first fit (``_call``), which registers these.
semi.METHODS.update(VARIANTS)


def _call(fn, args):
    return fn(*args)


class _WithVariants:
    """Wraps a runner so each task runs through this module (its workers then know the variants)."""

    def __init__(self, inner):
        self.inner = inner

    def run(self, tasks):
        return self.inner.run((key, _call, (fn, args)) for key, fn, args in tasks)


def main(env: str, out: str) -> None:
    from learner.bench.reward import BenchConfig, run_benchmark
    from learner.bench.runner import LocalPool

    cfg = replace(BenchConfig(), pool_seed=1)  # the validation pool: never the test split
    methods = ["pebble", "ns", "strapper", *VARIANTS]
    run_benchmark(env, [50, 200], methods, [0, 1, 2, 3, 4], out, cfg=cfg, runner=_WithVariants(LocalPool(2)))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python scripts/strapper_parts.py ENV OUT_DIR")
    main(sys.argv[1], sys.argv[2])
