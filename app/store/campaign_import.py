"""Pass 2 of a campaign import: the checked file's pairs written in chunks, each its own short transaction.

One transaction for a 100,000-pair file held SQLite's write lock for the whole import, so no annotator could
save a label meanwhile. Here each chunk commits on its own, and all-or-nothing holds as annotators and
exports see it: the pairs go into a run that is hidden while ``Run.importing_until`` is set (status
``created``, which nobody is served from; render workers do render it, so its first pairs are ready when it
opens). A new campaign is that run; pairs for an existing campaign go into a staging run
(``Run.import_into``) that is moved into it at the end in one statement. If the import fails, what it wrote
is removed; if its process died, the lease runs out and the next import removes it.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import Engine, delete, or_, select, update
from sqlmodel import Session

from app.store.campaigns import CampaignConfig, CampaignError, CampaignResult, Checked, digest, pair_row
from app.store.engine import transact
from app.store.models import Clip, Pair, Run
from app.store.queries import QueueError
from app.store.runs import create_run, set_labeling
from learner.pair_files import PairFileError, PairRecord, read_pair_file

#: Pairs per write transaction: ~14 MB of walker payloads, a lock of well under a second.
CHUNK = 500
#: How long an import's run stays hidden without news from it; renewed at every chunk.
LEASE = timedelta(minutes=10)


@dataclass(frozen=True)
class _Target:
    """Where the import writes (``stage``) and the campaign the pairs end up in (``run_id``)."""

    stage: str
    run_id: str
    created: bool  # the campaign is new (then stage == run_id)


def _remove(engine: Engine, stage: str, chunk: int) -> None:
    """Delete an unfinished import: its pairs in chunks (short locks again), their stored clips, then its run."""
    while True:
        ids = _delete_chunk(engine, stage, chunk)
        if not ids:
            break
    transact(engine, lambda s: s.exec(delete(Run).where(Run.id == stage, Run.importing_until.is_not(None))))


def _delete_chunk(engine: Engine, stage: str, chunk: int) -> list[str]:
    def go(s: Session) -> list[str]:
        rows = s.exec(select(Pair.id, Pair.left_clip, Pair.right_clip, Pair.left_clip_webm, Pair.right_clip_webm)
                      .where(Pair.run_id == stage).limit(chunk)).all()  # fmt: skip
        ids = [r[0] for r in rows]
        if ids:
            clips = [name for r in rows for name in r[1:] if name]
            s.exec(delete(Clip).where(Clip.name.in_(clips)))  # a server database's copies (files stay: no media dir)
            s.exec(delete(Pair).where(Pair.id.in_(ids)))
        return ids

    return transact(engine, go)


def remove_stale(engine: Engine, now: datetime, chunk: int = CHUNK) -> list[str]:
    """Remove the imports whose lease ran out before ``now`` (their process died); returns their run ids."""
    with Session(engine) as s:
        stale = list(s.exec(select(Run.id).where(Run.importing_until < now)).scalars())
    for run_id in stale:
        _remove(engine, run_id, chunk)
    return stale


def _begin(s: Session, cfg: CampaignConfig, now: datetime, until: datetime) -> _Target:
    run = s.get(Run, cfg.run_id) if cfg.run_id else None
    if run is not None:
        if not run.campaign or run.env != cfg.env or run.import_into is not None:
            raise CampaignError(f"run {run.id} exists and is not a campaign of {cfg.env}")
        busy = s.exec(select(Run.id).where(Run.importing_until.is_not(None),
                                           or_(Run.id == run.id, Run.import_into == run.id))).first()  # fmt: skip
        if busy is not None:
            raise CampaignError(f"run {run.id} is being imported by another `campaign new`: wait for it to end")
        stage = Run(id=f"import-{uuid.uuid4().hex[:12]}", env=cfg.env, method="campaign", campaign=True,
                    importing_until=until, import_into=run.id, created_at=now, updated_at=now)  # fmt: skip
        s.add(stage)
        s.flush()
        return _Target(stage.id, run.id, False)
    try:
        run = create_run(s, cfg.env, "campaign", "human", 0, {"labels_wanted": cfg.k}, now, cfg.run_id,
                         cfg.instruction)  # fmt: skip
        run.campaign, run.importing_until = True, until
        set_labeling(s, run.id, now, **cfg.gold())
    except QueueError as exc:
        raise CampaignError(exc.message) from None
    return _Target(run.id, run.id, True)


def _renew(s: Session, stage: str, until: datetime) -> None:
    renewed = s.exec(update(Run).where(Run.id == stage, Run.importing_until.is_not(None))
                     .values(importing_until=until)).rowcount  # fmt: skip
    if renewed != 1:  # another import took this one for dead (a chunk stalled past LEASE) and removed it
        raise CampaignError(f"the import into run {stage} was removed while it ran: import again")


def _write_chunk(s: Session, rows: list[tuple[int, Pair]], target: _Target, until: datetime, path) -> int:
    """Insert the chunk's pairs the campaign lacks; returns how many it had already."""
    _renew(s, target.stage, until)
    ids = [row.id for _, row in rows]
    have = dict(s.exec(select(Pair.id, Pair.run_id).where(Pair.id.in_(ids))).all())
    present = 0
    for line, row in rows:
        owner = have.get(row.id)
        if owner == target.run_id:
            present += 1
        elif owner is not None:
            raise CampaignError(f"{path}: line {line}: pair_id {row.id} belongs to run {owner}")
        else:
            s.add(row)
    s.flush()
    return present


def _finish(s: Session, target: _Target, cfg: CampaignConfig, now: datetime, until: datetime) -> None:
    _renew(s, target.stage, until)
    if target.created:  # a researcher who stopped it meanwhile keeps it stopped
        run = s.get(Run, target.stage)
        run.importing_until, run.updated_at = None, now
        if run.status == "created" and cfg.start:
            run.status = "running"
        s.add(run)
        return
    s.exec(update(Pair).where(Pair.run_id == target.stage).values(run_id=target.run_id))
    s.exec(delete(Run).where(Run.id == target.stage))


def import_campaign(engine: Engine, checked: Checked, cfg: CampaignConfig, now: datetime,
                    tick: Callable[[], None] | None = None, chunk: int = CHUNK) -> CampaignResult:  # fmt: skip
    """Pass 2: the run (made, or the existing campaign ``cfg.run_id``) and every new pair of the checked file,
    ``chunk`` pairs per transaction, visible to annotators only once all are in; ``CampaignError`` and nothing
    left written if a pair belongs to another run or the file changed."""
    t0 = time.monotonic()

    def lease() -> datetime:  # ``now`` moved on by the time spent: the caller's clock may be a test's
        return now + timedelta(seconds=time.monotonic() - t0) + LEASE

    remove_stale(engine, now, chunk)
    target = transact(engine, _begin, cfg, now, lease())
    try:
        added, present, lines = _write_all(engine, checked, cfg, now, target, lease, tick, chunk)
        transact(engine, _finish, target, cfg, now, lease())
    except BaseException:
        _remove(engine, target.stage, chunk)
        raise
    return CampaignResult(target.run_id, target.created, added, present, lines)


def _write_all(engine: Engine, checked: Checked, cfg: CampaignConfig, now: datetime, target: _Target,
               lease: Callable[[], datetime], tick: Callable[[], None] | None, chunk: int
               ) -> tuple[int, int, int]:  # fmt: skip
    path = checked.path
    added = present = lines = 0
    rows: list[tuple[int, Pair]] = []
    done: set[str] = set()

    def flush() -> None:
        nonlocal added, present
        if rows:
            had = transact(engine, _write_chunk, rows, target, lease(), path)
            present += had
            added += len(rows) - had
            rows.clear()

    try:
        for rec in read_pair_file(path, require_states=True, check_physics=False):
            lines += 1
            if rec.pair_id not in done:  # else another label of a pair already taken (its labels went into meta)
                rows.append((rec.line, _row(rec, checked, cfg, target, now)))
                done.add(rec.pair_id)
            if len(rows) >= chunk:
                flush()
            if tick is not None:
                tick()
        flush()
    except (PairFileError, OSError) as exc:
        raise CampaignError(f"the file changed while it was imported: {exc}") from None
    if lines != checked.lines:
        raise CampaignError(f"{path}: the file changed while it was imported ({lines} lines, not {checked.lines})")
    return added, present, lines


def _row(rec: PairRecord, checked: Checked, cfg: CampaignConfig, target: _Target, now: datetime) -> Pair:
    first = checked.first.get(rec.pair_id, (0, b""))
    if first[1] != digest(rec):
        raise CampaignError(f"{checked.path}: line {rec.line}: the file changed while it was imported")
    # Served in file order: the queue and the render workers take the oldest first.
    at = now + timedelta(microseconds=first[0])
    return pair_row(rec, target.stage, cfg.k, checked.old_labels.get(rec.pair_id, []), at)
