"""One seed's data at one budget: labeled, unlabeled and held-out pairs, kept apart.

A generated pool is split by ``group`` (episode on DMC, goal seed on Meta-World), then held-out
segments that nearly duplicate a training segment are dropped (scripted rollouts repeat themselves),
so the held-out score measures generalisation, not recall. Trap twins keep their group, so a twin
pair is held out whole. A JSONL file of pairs is split by pair.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from learner.bench.pool import Pool
from learner.types import PairBatch, SegmentBatch

#: Two segments are near-duplicates when their RMS difference, in units of each feature's std over
#: the pool, is below this over the labeled window (random pairs of segments sit near 1.4).
NEAR_DUPLICATE_RMS = 0.05


class Split(NamedTuple):
    """One seed's data at one budget; segments are ``H + 2·margin`` steps, labels about the centre."""

    labeled: PairBatch
    unlabeled: PairBatch
    test: PairBatch
    test_trap: np.ndarray  # (T,) bool: held-out pair is a similarity-trap twin
    test_segments: SegmentBatch  # held-out segments for the Spearman correlation
    margin: int  # steps outside the labeled window on each side
    index: dict[str, np.ndarray]  # which rows each split took (disjointness checks)
    info: dict  # counts: near-duplicates dropped, held-out twins


def segments(pool: Pool, idx: np.ndarray) -> SegmentBatch:
    """Pool rows ``idx`` as a SegmentBatch (``starts`` = the rows, for provenance)."""
    return SegmentBatch(pool.obs[idx], pool.actions[idx], pool.rewards[idx], idx.astype(np.int64),
                        successes=pool.successes[idx])  # fmt: skip


def pairs_of(pool: Pool, ij: np.ndarray) -> PairBatch:
    """Pairs of pool rows ``ij`` ``(N, 2)``."""
    return PairBatch(segments(pool, ij[:, 0]), segments(pool, ij[:, 1]))


def near_duplicates(pool: Pool, test: np.ndarray, train: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Bool per ``test`` row: some ``train`` segment is within :data:`NEAR_DUPLICATE_RMS` of it."""
    m, h = pool.margin, pool.obs.shape[1] - 2 * pool.margin
    feats = np.concatenate([pool.obs, pool.actions], -1)[:, m : m + h]  # (N, H, D)
    std = feats.reshape(-1, feats.shape[-1]).std(0)
    used = std > 1e-3  # constant features (Meta-World's empty object slots) say nothing and would blow up
    x = (feats[..., used] / std[used]).reshape(len(feats), -1).astype(np.float64)  # (N, H·D_used)
    a, b = x[test], x[train]
    bb = (b * b).sum(1)
    out = np.zeros(len(test), bool)
    for i in range(0, len(a), chunk):
        ai = a[i : i + chunk]
        d2 = (ai * ai).sum(1)[:, None] + bb[None] - 2 * ai @ b.T  # (c, n_train) squared distances
        out[i : i + chunk] = d2.min(1) / x.shape[1] < NEAR_DUPLICATE_RMS**2 if len(b) else False
    return out


def random_pairs(rng: np.random.Generator, segs: np.ndarray, n: int, taken: set) -> np.ndarray:
    """``n`` distinct unordered pairs of different segments from ``segs``, none in ``taken``."""
    out: list[tuple[int, int]] = []
    limit = len(segs) * (len(segs) - 1) // 2 - len(taken)
    n = min(n, max(0, limit))
    while len(out) < n:
        i, j = rng.choice(segs, 2, replace=False)
        key = (min(i, j), max(i, j))
        if key not in taken:
            taken.add(key)
            out.append((int(i), int(j)))
    return np.asarray(out, np.int64).reshape(-1, 2)


def _mix(rng: np.random.Generator, segs: np.ndarray, traps: np.ndarray, n: int, frac: float, taken: set):
    """``n`` pairs: ``frac`` of them trap twins (while any are left in ``traps``), the rest random."""
    k = min(len(traps), int(round(frac * n)))
    ij = np.concatenate([traps[:k], random_pairs(rng, segs, n - k, taken)])
    flip = rng.random(len(ij)) < 0.5  # trap originals are not always on the left
    ij[flip] = ij[flip, ::-1]
    return ij[rng.permutation(len(ij))], traps[k:]


def pool_split(pool: Pool, n_labeled: int, n_unlabeled: int, seed: int, test_fraction: float,
               eval_pairs: int, trap_fraction: float) -> Split:  # fmt: skip
    """Groups split train/held-out by ``seed``; labeled and unlabeled pairs drawn apart from train."""
    rng = np.random.default_rng([seed, 7])
    groups = rng.permutation(np.unique(pool.group))
    test_groups = groups[: max(1, int(round(test_fraction * len(groups))))]
    in_test = np.isin(pool.group, test_groups)
    train_segs, test_segs = np.flatnonzero(~in_test), np.flatnonzero(in_test)
    dup = np.zeros(len(pool), bool)
    dup[test_segs] = near_duplicates(pool, test_segs, train_segs)
    test_segs = test_segs[~dup[test_segs]]
    # Random pairs (and the Spearman set) use the rolled-out segments; twins appear in trap pairs only.
    regular = pool.source != list(pool.source_names).index("trap_twin")
    train_random, test_random = np.flatnonzero(~in_test & regular), np.flatnonzero(in_test & regular & ~dup)
    trap = pool.trap_pairs
    trap_test = in_test[trap[:, 0]] if len(trap) else np.zeros(0, bool)
    trap_ok = ~(dup[trap[:, 0]] | dup[trap[:, 1]]) if len(trap) else np.zeros(0, bool)
    train_traps, test_traps = rng.permutation(trap[~trap_test]), trap[trap_test & trap_ok]
    taken: set = {(min(i, j), max(i, j)) for i, j in trap}
    test_ij = np.concatenate([random_pairs(rng, test_random, eval_pairs, taken), test_traps])
    test_trap = np.arange(len(test_ij)) >= len(test_ij) - len(test_traps)
    lab, rest = _mix(rng, train_random, train_traps, n_labeled, trap_fraction, taken)
    if len(lab) < n_labeled:
        raise ValueError(f"the pool's training part has only {len(lab)} distinct pairs for {n_labeled} labels "
                         f"(seed {seed}); build a larger pool")  # fmt: skip
    unl, _ = _mix(rng, train_random, rest, n_unlabeled, trap_fraction, taken)
    info = {"near_duplicates_dropped": int(dup.sum()), "test_traps": len(test_traps),
            "test_groups": len(test_groups), "groups": len(groups)}  # fmt: skip
    return Split(pairs_of(pool, lab), pairs_of(pool, unl), pairs_of(pool, test_ij), test_trap,
                 segments(pool, test_segs[regular[test_segs]]), pool.margin,
                 {"labeled": lab, "unlabeled": unl, "test": test_ij, "train_segments": train_segs,
                  "test_segments": test_segs}, info)  # fmt: skip


def file_split(pairs: PairBatch, trap: np.ndarray, n_labeled: int, n_unlabeled: int, seed: int,
               test_fraction: float, margin: int = 0) -> Split:  # fmt: skip
    """Pairs of a JSONL file split by ``seed``: held-out share first, then labeled, then unlabeled."""
    rng = np.random.default_rng([seed, 7])
    order = rng.permutation(len(pairs))
    n_test = max(1, int(round(test_fraction * len(pairs))))
    test, rest = order[:n_test], order[n_test:]
    if n_labeled > len(rest):
        raise ValueError(f"{n_labeled} labels asked for but only {len(rest)} non-held-out pairs in the file")
    lab, unl = rest[:n_labeled], rest[n_labeled : n_labeled + n_unlabeled]
    tp = pairs.take(test)
    segs = SegmentBatch(*(None if a is None else np.concatenate([a, b])
                          for a, b in zip(tp.left, tp.right, strict=True)))  # fmt: skip
    return Split(pairs.take(lab), pairs.take(unl), tp, trap[test], segs, margin,
                 {"labeled": lab, "unlabeled": unl, "test": test}, {"test_traps": int(trap[test].sum())})  # fmt: skip
