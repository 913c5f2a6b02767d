"""``preflab pairs make --source run:ID``: new pairs cut from the segments a run in the database stored.

A run's ``pairs`` rows (what its learner asked, or a campaign's imported pairs) hold each side's observations,
actions, true rewards and per-step physics states: the same arrays a pairs file carries. Each stored side is
cut into consecutive segments of L steps, duplicates (the same steps asked twice) are dropped, and 2N of
them are drawn with the seed and paired. Gold copies and sides without states are left out.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Engine, func, select
from sqlmodel import Session

from app.store.models import Pair, Run
from app.store.payload import SIDES, decode_payload
from app.store.runs import run_config
from learner.envs import ENVS, make_env
from learner.pair_files import PairRecord, Side
from learner.pair_make import MakeConfig

#: Stored pairs read per query: bounds memory to a chunk of payloads (~25 kB each) on either pass.
CHUNK = 200


@dataclass(frozen=True)
class _Cut:
    """Where one segment of the file comes from: a stored pair's side, from step ``offset``."""

    pair_id: str
    side: str
    offset: int


def _run_id(cfg: MakeConfig) -> str:
    kind, _, run_id = cfg.source.partition(":")
    if kind != "run" or not run_id:
        raise ValueError(f"not a run source: {cfg.source!r} (use run:ID)")
    return run_id


def _stored(s: Session, run_id: str, after: str | None, ids: list[str] | None = None) -> list[Pair]:
    """A chunk of the run's own pairs (not gold copies) in id order, after ``after`` or among ``ids``."""
    q = select(Pair).where(Pair.run_id == run_id, Pair.gold_of.is_(None))
    q = q.where(Pair.id.in_(ids)) if ids is not None else q.where(Pair.id > after) if after else q
    return list(s.exec(q.order_by(Pair.id).limit(CHUNK if ids is None else None)).scalars())


def stored_length(engine: Engine, run_id: str) -> int:
    """The longest segment run ``run_id`` stored (``pairs make``'s default L for it); 1 if it has none, so
    the run's own check says what is wrong."""
    with Session(engine) as s:
        longest = s.exec(select(func.max(Pair.segment_length)).where(Pair.run_id == run_id)).scalar_one()
    return int(longest or 1)


def _scene_of_seed(run: Run) -> dict:
    """The scene the run's learner drew its pairs in (as the render worker does): its env's seed's."""
    if not (ENVS[run.env].scene_bodies or ENVS[run.env].scene_sites):
        return {}  # dm_control: one model whatever the seed
    try:
        seed = run_config(run).loop.seed
    except (ValueError, TypeError, KeyError):
        seed = 0
    env = make_env(run.env, seed=seed)
    try:
        return env.scene()
    finally:
        env.close()


def _plan(engine: Engine, cfg: MakeConfig) -> tuple[Run, list[_Cut], str]:
    """Check the run and list its distinct cuts, in stored order; a one-line ``ValueError`` if it cannot serve."""
    run_id, length, state_dim = _run_id(cfg), cfg.segment_length, _state_dim(cfg.env)
    cuts: list[_Cut] = []
    seen: set[bytes] = set()
    content = hashlib.sha256()  # of every distinct cut: a run that stored more pairs makes other ids
    stored = with_states = 0
    longest = 0
    with Session(engine) as s:
        run = s.get(Run, run_id)
        if run is None:
            raise ValueError(f"no run {run_id!r} in the database")
        if run.env != cfg.env:
            raise ValueError(f"run {run_id} is a {run.env} run, not {cfg.env}")
        s.expunge(run)
        after = None
        while chunk := _stored(s, run_id, after):
            after = chunk[-1].id
            for pair in chunk:
                stored += 1
                arrays = decode_payload(pair.payload)
                if any(arrays[f"{side}_states"].shape[1:] != (state_dim,) for side in SIDES):
                    continue  # no states (a learner without them), or another width: nothing to render
                with_states += 1
                longest = max(longest, pair.segment_length)
                for side in SIDES:
                    for offset in range(0, pair.segment_length - length + 1, length):
                        key = _digest(arrays, side, offset, length)
                        if key not in seen:
                            seen.add(key)
                            content.update(key)
                            cuts.append(_Cut(pair.id, side, offset))
            s.expunge_all()
    if not stored:
        raise ValueError(f"run {run_id} has no stored pairs to cut segments from")
    if not with_states:
        raise ValueError(f"run {run_id}'s {stored} stored pairs carry no physics states: nothing to render")
    if longest < length:
        raise ValueError(f"run {run_id}'s segments have {longest} steps: --segment-length must be at most {longest}")
    if len(cuts) < 2 * cfg.pairs:
        raise ValueError(f"run {run_id} has {len(cuts)} distinct segments of {length} steps: at most "
                         f"{len(cuts) // 2} pairs, not {cfg.pairs}")  # fmt: skip
    return run, cuts, content.hexdigest()


def _state_dim(env_name: str) -> int:
    env = make_env(env_name, seed=0)
    try:
        return env.state_dim
    finally:
        env.close()


def _digest(arrays: dict[str, np.ndarray], side: str, offset: int, length: int) -> bytes:
    h = hashlib.sha256()
    for field in ("obs", "actions", "states"):
        h.update(np.ascontiguousarray(arrays[f"{side}_{field}"][offset : offset + length]).tobytes())
    return h.digest()[:16]


def run_pairs(engine: Engine, cfg: MakeConfig) -> Iterator[PairRecord]:
    """``cfg.pairs`` unlabeled pairs of the run ``cfg.source`` names (``run:ID``); the run is checked at once,
    so an unknown run or one with nothing to cut raises here, before anything is written."""
    run, cuts, content = _plan(engine, cfg)
    rng = np.random.default_rng(cfg.seed)
    chosen = [cuts[i] for i in rng.permutation(len(cuts))[: 2 * cfg.pairs]]  # (2N,): pairs are (2i, 2i+1)
    digest = hashlib.sha256(f"{cfg.env}|{cfg.source}|{content}|{cfg.seed}|{cfg.segment_length}".encode())
    return _generate(engine, cfg, run, chosen, digest.hexdigest()[:10])


def _generate(engine: Engine, cfg: MakeConfig, run: Run, chosen: list[_Cut], digest: str) -> Iterator[PairRecord]:
    seed_scene, h = None, cfg.segment_length
    for lo in range(0, len(chosen), 2 * CHUNK):
        block = chosen[lo : lo + 2 * CHUNK]
        with Session(engine) as s:
            rows = {p.id: (decode_payload(p.payload), p.scene, p.meta or {})
                    for p in _stored(s, run.id, None, sorted({c.pair_id for c in block}))}  # fmt: skip
        sides: list[tuple[Side, dict]] = []
        for cut in block:
            arrays, scenes, meta = rows[cut.pair_id]
            if not scenes and seed_scene is None:  # a learner's pair: drawn in its run's seed's scene
                seed_scene = _scene_of_seed(run)
            window, key = slice(cut.offset, cut.offset + h), cut.side
            true = arrays[f"{key}_true_rewards"]
            side = Side(arrays[f"{key}_obs"][window].astype(np.float32),
                        arrays[f"{key}_actions"][window].astype(np.float32),
                        true[window].astype(np.float32) if true.shape[0] else None,  # a file without them
                        arrays[f"{key}_states"][window].astype(np.float64),
                        scenes[key] if scenes else seed_scene)  # fmt: skip
            start = int(meta.get(f"{key}_start", -1))  # the learner's buffer index; -1: unknown
            sides.append((side, {"pair": cut.pair_id, "side": key, "offset": cut.offset,
                                 "start": start + cut.offset if start >= 0 else -1}))  # fmt: skip
        for i in range(0, len(sides), 2):
            (left, lmeta), (right, rmeta) = sides[i], sides[i + 1]
            n = (lo + i) // 2
            meta = {"made_by": "preflab pairs make", "source": cfg.source, "seed": cfg.seed,
                    "left": lmeta, "right": rmeta}  # fmt: skip
            yield PairRecord(f"{cfg.env}-{digest}-{n:06d}", cfg.env, h, left, right, None,
                             f"pairs-{cfg.env}-{digest}", {"meta": meta, "tags": []})  # fmt: skip
