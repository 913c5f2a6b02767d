"""Which pair an annotator gets next: qualification gold first, then the queue with a little gold mixed in.

Per run (``app.store.gold``): while an annotator is qualifying there, only gold pairs of that run; once
passed, the run's queue, with a keyed draw at ``Run.gold_rate`` handing a gold pair instead; after failing,
nothing of that run, and while my last qualification answers are still inside their undo window
(``pending``), nothing of it yet. An excluded annotator gets nothing. Everything else is ``queries.claim_next``.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, fields
from datetime import datetime, timedelta

from sqlalchemy import exists, func, or_, select
from sqlalchemy.orm import aliased
from sqlmodel import Session

from app.store import gold, queries
from app.store.handout import Handout, handout
from app.store.models import Annotator, Label, LetIn, Pair, Run


def _draw(seed: str, annotator_id: int, n: int) -> float:
    """A uniform number in [0, 1) fixed by (annotator, how many answers so far), unpredictable to them."""
    digest = hmac.new(seed.encode(), f"gold:{annotator_id}:{n}".encode(), hashlib.sha256).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


@dataclass(frozen=True)
class RunView:
    """What the hand-out reads of a run: a snapshot by Core (an ORM ``Run`` per request was the last ORM
    load on the path), never written back (``gold.ensure_gold`` stamps its scan by an UPDATE)."""

    id: str
    env: str
    gold_first: int
    gold_pass: int
    gold_rate: float
    gold_margin: float
    gold_scan_at: datetime | None
    instruction: str | None
    watch_first: bool | None


_RUN_COLUMNS = tuple(Run.__table__.c[f.name] for f in fields(RunView))


@dataclass(frozen=True)
class _RunWork:
    """A running run with work, and what the hand-out needs to know about me there."""

    run: RunView
    gold_pairs: int  # the run's gold pairs
    let_in: bool


@dataclass(frozen=True)
class _Me:
    """What the hand-out needs to know about me, read with the runs."""

    excluded: bool | None  # None: no such account
    live_gold: str | None  # a gold pair handed to me, unanswered, whose serve has not run out
    answered: int  # how many answers I have given (the gold draw's counter)
    held: str | None  # my live reservation (the oldest), and its run
    held_run: str | None


_GOLD = aliased(Pair, name="gold")


def _build_runs_query():
    me, now, exclude = queries.ME, queries.NOW, queries.EXCLUDE
    # EXISTS stops at the first such pair of each run; two of them, so each walks its own index (the open
    # pairs' partial index, the gold index) instead of every pair of the run.
    has_work = or_(
        exists().where(Pair.run_id == Run.id, Pair.labels_count < Pair.labels_wanted, Pair.render_status == "ready"),
        exists().where(_GOLD.run_id == Run.id, _GOLD.gold_answer.is_not(None), _GOLD.render_status == "ready"),
    )
    # Every run's gold count (its index, ix_pairs_run_gold_id): the gold draw below needs it as much as
    # qualification does, and knowing it is 0 saves a draw three statements.
    gold_pairs = (select(func.count()).select_from(_GOLD)
                  .where(_GOLD.run_id == Run.id, _GOLD.gold_answer.is_not(None)).scalar_subquery())  # fmt: skip
    let_in = exists().where(LetIn.run_id == Run.id, LetIn.annotator_id == me)
    excluded = select(Annotator.excluded).where(Annotator.id == me).scalar_subquery()
    answered = select(func.count()).select_from(Label).where(Label.annotator_id == me).scalar_subquery()
    held = (select(Pair.run_id).where(Pair.reserved_by == me, Pair.reserved_until >= now, Pair.id.not_in(exclude))
            .order_by(Pair.shown_at, Pair.id).limit(1))  # fmt: skip
    return (
        select(*_RUN_COLUMNS, gold_pairs, let_in, excluded, gold.live_serve_id(me, now, exclude), answered,
               held.with_only_columns(Pair.id).scalar_subquery(), held.scalar_subquery())
        .where(Run.status == "running", has_work)
        .order_by(Run.created_at, Run.id)
    )  # fmt: skip


_RUNS_QUERY = _build_runs_query()  # built once (parameters me, now, exclude): it runs on every request for a pair


def _runs_with_work(session: Session, annotator_id: int, now: datetime, exclude: tuple[str, ...]):
    """``(runs, me)``: the running runs that have ready pairs someone could be given, or gold pairs, oldest
    first (a stopped run serves nothing: its learner is not there to use the answers), each with its gold
    count and whether I was let in; and what the hand-out needs to know about me (``_Me``). One statement."""
    params = {"me": annotator_id, "now": now, "exclude": list(exclude)}
    rows = session.connection().execute(_RUNS_QUERY, params).all()
    if not rows:
        return [], _Me(None, None, 0, None, None)
    n = len(_RUN_COLUMNS)
    works = [_RunWork(RunView(*row[:n]), row[n], bool(row[n + 1])) for row in rows]
    return works, _Me(*rows[0][n + 2 :])


def next_pair(
    session: Session,
    annotator_id: int,
    now: datetime,
    lease_s: int,
    exclude: tuple[str, ...] = (),
    seed: str = "",
    undo_s: float = 0,
) -> tuple[Handout | None, RunView | None]:
    """Reserve (or hand out, for gold) the next pair for ``annotator_id`` and return it with its run;
    ``(None, None)`` when there is none for me. Gold answers younger than ``undo_s`` do not count toward
    qualification yet (``gold.qualification``)."""
    works, me = _runs_with_work(session, annotator_id, now, exclude)
    runs = {work.run.id: work.run for work in works}  # held here: the session keeps loaded rows weakly
    pair = _next(session, annotator_id, now, lease_s, exclude, seed, undo_s, works, me)
    return pair, runs.get(pair.run_id) if pair is not None else None


def _next(session: Session, annotator_id: int, now: datetime, lease_s: int, exclude: tuple[str, ...], seed: str,
          undo_s: float, works: list[_RunWork], me: _Me) -> Handout | None:  # fmt: skip
    if me.excluded is None or me.excluded:
        return None
    if me.live_gold is not None:
        return handout(session, me.live_gold)
    allowed: list[str] = []
    settled = now - timedelta(seconds=undo_s) if undo_s > 0 else None
    for work in works:
        run = work.run
        have = work.gold_pairs  # the run's gold pairs, as of this transaction
        scanned = False  # the snapshot's gold_scan_at does not move when this request scans
        q = gold.qualification(session, annotator_id, run, settled, have, work.let_in)
        # off: too few gold pairs to qualify anyone; provisional: none left for me, as of now
        provisional = q.status in ("off", "provisional")
        if provisional and gold.scan_due(run, now) and have < q.first:
            scanned = True
            if (now_have := gold.ensure_gold(session, run, q.first, now, annotator_id)) > have:  # new gold pairs
                have = now_have
                q = gold.qualification(session, annotator_id, run, settled)
                provisional = q.status in ("off", "provisional")
        if q.status == "qualifying":
            pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed)
            if pair is not None:
                return pair
            continue  # my gold pairs are with me already (the page preloads): the queue waits
        if q.status in ("failed", "pending"):
            continue
        if run.gold_rate > 0 and not provisional:  # provisional: nothing to draw until a new scan
            if _draw(seed, annotator_id, me.answered + len(exclude)) < run.gold_rate:
                pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed) if have else None
                # I have seen every gold pair (or there is none): promote one more clear pair, if any; only
                # when a scan is due, as ensure_gold would decide after two counts and a scan otherwise
                if pair is None and not scanned and gold.scan_due(run, now):
                    if gold.ensure_gold(session, run, have + 1, now, annotator_id) > have:
                        pair = gold.serve_gold(session, annotator_id, run.id, now, lease_s, exclude, seed)
                if pair is not None:
                    return pair
        allowed.append(run.id)
    if not allowed:
        return None
    if me.held is not None and me.held_run in allowed:
        return handout(session, me.held)
    # my live reservation, if any, is of a run I may not label now: look for another of mine
    return queries.claim_next(session, annotator_id, now, lease_s, exclude, tuple(allowed), mine=me.held is not None)
