"""The labeling queue: claim the next pair, answer it, take the answer back, count progress.

Every function takes a ``Session`` and an explicit ``now`` (aware UTC), so tests drive time. Writes are
meant to run inside ``db.transact`` (one short ``BEGIN IMMEDIATE`` transaction each). Claims are a
conditional UPDATE whose rowcount says who won (RELIABILITY 10); on Postgres candidates are picked
with ``FOR UPDATE SKIP LOCKED``.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
from datetime import datetime, timedelta

from sqlalchemy import and_, bindparam, exists, insert, or_, select, true, update
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app.store.gold import aware, gold_copy_answered, serve_of
from app.store.handout import COLUMNS as HANDOUT
from app.store.handout import Handout, from_row, handout
from app.store.models import CHOICES, Annotator, GoldServe, Label, Pair

CANDIDATES = 8
#: What a late answer hears, on any pair: the reservation (or gold serve) ran out.
EXPIRED = "your time on this pair ran out: ask for the next pair"


class QueueError(Exception):
    """A request the queue refuses; ``status`` is the HTTP status the API answers with."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def is_free(now: datetime):
    """SQL: the pair is held by nobody, or its reservation ran out before ``now``."""
    return or_(Pair.reserved_by.is_(None), Pair.reserved_until < now)


def not_labeled_by(annotator_id: int):
    """SQL: ``annotator_id`` has not answered the pair."""
    return ~exists().where(and_(Label.pair_id == Pair.id, Label.annotator_id == annotator_id))


#: The hot path's statements are built once, with these parameters (building SQL costs more CPU than
#: running it: ~0.5 ms per subquery); SQLAlchemy then compiles each once too.
ME = bindparam("me")
NOW = bindparam("now", type_=Pair.__table__.c.reserved_until.type)
UNTIL = bindparam("until", type_=Pair.__table__.c.reserved_until.type)
EXCLUDE = bindparam("exclude", expanding=True)
RUNS = bindparam("runs", expanding=True)


@functools.cache
def _claim_statements(postgres: bool, with_runs: bool):
    """``(held, wanted, take_first, take)``: my live reservation, the first free pair, "reserve the first
    free pair" in one statement, and "reserve this pair" (``take(pair_id)``), for one dialect and filter."""
    in_runs = Pair.run_id.in_(RUNS) if with_runs else true()
    held = (
        select(*HANDOUT)
        .where(Pair.reserved_by == ME, Pair.reserved_until >= NOW, Pair.id.not_in(EXCLUDE), in_runs)
        .order_by(Pair.shown_at, Pair.id)
        .limit(1)
    )
    wanted = (
        select(Pair.id)
        .where(
            Pair.render_status == "ready",
            Pair.labels_count < Pair.labels_wanted,
            is_free(NOW),
            not_labeled_by(ME),
            ~gold_copy_answered(ME),  # not seen already, as a gold pair
            Pair.id.not_in(EXCLUDE),
            in_runs,
        )
        .order_by(Pair.created_at, Pair.id)
        .limit(1)
    )
    if postgres:  # lock just this row; concurrent claimers skip to the next one
        wanted = wanted.with_for_update(skip_locked=True)

    def take(pair_id):
        return (
            update(Pair)
            .where(Pair.id == pair_id, Pair.labels_count < Pair.labels_wanted, is_free(NOW))
            .values(reserved_by=ME, reserved_until=UNTIL, shown_at=NOW)
        )

    return held, wanted, take(wanted.correlate(None).scalar_subquery()).returning(*HANDOUT), take(bindparam("pair_id"))


def claim_next(
    session: Session,
    annotator_id: int,
    now: datetime,
    lease_s: int,
    exclude: tuple[str, ...] = (),
    runs: tuple[str, ...] | None = None,
    mine: bool = True,
) -> Handout | None:
    """Reserve a ready pair for ``annotator_id`` for ``lease_s`` seconds; my live reservation first.
    ``runs``: only pairs of these runs (``app.store.assign`` passes the runs I am qualified for);
    ``mine=False``: the caller knows I hold no live reservation (it asked in the same transaction)."""
    postgres = session.get_bind().dialect.name == "postgresql"
    held, wanted, take_first, take = _claim_statements(postgres, runs is not None)
    params = {"me": annotator_id, "now": now, "until": now + timedelta(seconds=lease_s), "exclude": list(exclude)}
    if runs is not None:
        params["runs"] = list(runs)
    conn = session.connection()  # Core on the session's connection: a hand-out is read, never an ORM object
    if mine and (row := conn.execute(held, params).first()) is not None:
        return from_row(row)
    # One statement in the common case: pick the first free pair and reserve it, read back by RETURNING.
    # The pick runs inside the UPDATE, in this write transaction (SQLite: BEGIN IMMEDIATE, nobody else
    # writes; PostgreSQL: the row is locked by the pick), so its conditions still hold when the UPDATE runs.
    if (row := conn.execute(take_first, params).first()) is not None:
        return from_row(row)
    tried: list[str] = []  # nothing taken: the queue is empty for me, or (PostgreSQL) a race; look one by one
    for _ in range(CANDIDATES):
        pair_id = session.exec(wanted, params={**params, "exclude": [*exclude, *tried]}).scalar_one_or_none()
        if pair_id is None:
            return None
        took = session.exec(take, params={**params, "pair_id": pair_id},
                            execution_options={"synchronize_session": False})  # fmt: skip
        if took.rowcount == 1:
            return handout(session, pair_id)
        tried.append(pair_id)
    return None


def shown_swapped(seed: str, annotator_id: int, pair_id: str) -> bool:
    """Whether ``annotator_id`` sees ``pair_id`` with its sides swapped: a keyed draw (``seed``, e.g. the
    app's secret), fair, independent per (annotator, pair), the same every time it is asked, unpredictable
    to the annotator. Position bias then shows up as a left-press rate away from 0.5, and cancels out."""
    digest = hmac.new(seed.encode(), f"{annotator_id}:{pair_id}".encode(), hashlib.sha256).digest()
    return bool(digest[0] & 1)


SWAP_CHOICE = {"left": "right", "right": "left", "equal": "equal", "skip": "skip"}


#: An answer on an ordinary ready pair I hold, in time, with a label still wanted, my account not paused.
_ANSWER = (
    update(Pair)
    .where(Pair.id == bindparam("pair_id"), Pair.labels_count < Pair.labels_wanted, Pair.reserved_by == ME,
           Pair.reserved_until >= NOW, Pair.render_status == "ready", Pair.gold_answer.is_(None),
           ~exists().where(Annotator.id == ME, Annotator.excluded == true()))
    .values(labels_count=Pair.labels_count + 1, reserved_by=None, reserved_until=None)
    .returning(Pair.shown_at)
)  # fmt: skip


def submit_label(
    session: Session,
    pair_id: str,
    annotator_id: int,
    choice: str,
    now: datetime,
    client_ms: int | None = None,
    swapped: bool = False,
) -> int:
    """Store ``annotator_id``'s answer and return its label id; raise ``QueueError`` (404/409/400) and write
    nothing if refused.

    ``choice`` is what the person pressed on the page; with ``swapped`` it is mapped back to the
    learner's order here, once (RELIABILITY 29), and the label records ``swapped``."""
    if choice not in CHOICES:
        raise QueueError(400, f"choice must be one of {', '.join(CHOICES)}")
    # The common case in one statement: an ordinary ready pair I hold, in time, with a label still wanted,
    # and my account not paused. Anything else is told apart below, where nothing has been written yet.
    # On the connection: no ORM object is touched, so the ORM's bulk-UPDATE handling is only overhead.
    shown_at = session.connection().execute(_ANSWER, {"pair_id": pair_id, "me": annotator_id, "now": now}).first()
    if shown_at is not None:
        server_ms = max(0, int((now - aware(shown_at[0])).total_seconds() * 1000)) if shown_at[0] else None
        return _insert_label(session, pair_id, annotator_id, choice, now, _clamp_ms(server_ms, client_ms), swapped)
    pair = session.get(Pair, pair_id)
    if pair is None:
        raise QueueError(404, "unknown pair")
    me = session.get(Annotator, annotator_id)
    if me is not None and me.excluded:
        raise QueueError(403, "your account is paused by the researcher")
    if _label_of(session, pair_id, annotator_id) is not None:
        raise QueueError(409, "you already labeled this pair")
    if pair.render_status != "ready":
        raise QueueError(409, "pair is not ready to be labeled")
    if pair.gold_answer is not None:
        return _submit_gold(session, pair, annotator_id, choice, now, client_ms, swapped)
    if pair.reserved_by == annotator_id and pair.reserved_until is not None and aware(pair.reserved_until) < now:
        raise QueueError(409, EXPIRED)  # as for a gold pair: a late answer tells nothing about the pair
    response_ms = _response_ms(
        pair, annotator_id, now, client_ms
    )  # before the UPDATE clears shown_at's owner
    won = session.exec(
        update(Pair)
        .where(
            Pair.id == pair_id,
            Pair.labels_count < Pair.labels_wanted,
            Pair.reserved_by == annotator_id,  # only the holder of the reservation (RELIABILITY 28)
            Pair.reserved_until >= now,
        )
        .values(labels_count=Pair.labels_count + 1, reserved_by=None, reserved_until=None)
    ).rowcount
    if won != 1:
        session.refresh(pair)
        if pair.labels_count >= pair.labels_wanted:
            raise QueueError(409, "pair already has all its labels")
        raise QueueError(409, "this pair is not reserved for you: ask for the next pair")
    return _insert_label(session, pair_id, annotator_id, choice, now, response_ms, swapped)


_INSERT_LABEL = insert(Label.__table__).returning(Label.__table__.c.id)


def _insert_label(session: Session, pair_id: str, annotator_id: int, choice: str, now: datetime,
                  response_ms: int | None, swapped: bool) -> int:  # fmt: skip
    """The new label's id. One Core INSERT on the request's connection, every column given, no ``Label``
    object: nothing in the request reads it back, and building and dumping one was 8 % of an answer's CPU."""
    values = {"pair_id": pair_id, "annotator_id": annotator_id, "source": "human", "oracle_spec": None,
              "choice": SWAP_CHOICE[choice] if swapped else choice, "created_at": now, "response_ms": response_ms,
              "swapped": swapped, "excluded": False}  # fmt: skip
    try:
        return session.connection().execute(_INSERT_LABEL, values).scalar_one()
    except IntegrityError as exc:  # a concurrent double submit lost the race on the UNIQUE key
        raise QueueError(409, "you already labeled this pair") from exc


def _submit_gold(
    session: Session, pair: Pair, annotator_id: int, choice: str, now: datetime, client_ms: int | None,
    swapped: bool,
) -> int:
    """An answer on a gold pair: allowed to whoever it was handed to (its ``GoldServe``); counts nowhere
    but in that person's gold accuracy."""
    serve = serve_of(session, pair.id, annotator_id)
    if serve is None:
        raise QueueError(409, "this pair is not reserved for you: ask for the next pair")
    if aware(serve.until) < now:  # RELIABILITY 32: an answer given after the serve ran out counts nowhere
        raise QueueError(409, EXPIRED)
    label = Label(
        pair_id=pair.id, annotator_id=annotator_id, source="human",
        choice=SWAP_CHOICE[choice] if swapped else choice, created_at=now,
        response_ms=_clamp_ms(max(0, int((now - serve.shown_at).total_seconds() * 1000)), client_ms),
        swapped=swapped,
    )  # fmt: skip
    session.add(label)
    try:
        session.flush()
    except IntegrityError as exc:
        raise QueueError(409, "you already labeled this pair") from exc
    return label.id


def _response_ms(pair: Pair, annotator_id: int, now: datetime, client_ms: int | None) -> int | None:
    """Time from showing to answering: the server's measure from the reservation; the page's own (from
    when the clips played) only when it is within the server's."""
    server_ms = None
    if pair.reserved_by == annotator_id and pair.shown_at is not None:
        server_ms = max(0, int((now - pair.shown_at).total_seconds() * 1000))
    return _clamp_ms(server_ms, client_ms)


def _clamp_ms(server_ms: int | None, client_ms: int | None) -> int | None:
    if client_ms is None or client_ms < 0:
        return server_ms
    return client_ms if server_ms is None else min(client_ms, server_ms)


def _label_of(session: Session, pair_id: str, annotator_id: int) -> Label | None:
    return session.exec(
        select(Label).where(Label.pair_id == pair_id, Label.annotator_id == annotator_id)
    ).scalar_one_or_none()


def undo_label(
    session: Session, pair_id: str, annotator_id: int, now: datetime, window_s: int, lease_s: int
) -> None:
    """Delete my answer if it is younger than ``window_s``; the pair is reserved to me again. An excluded
    account cannot undo (its answers were set aside and their pairs reopened already: RELIABILITY 34)."""
    me = session.get(Annotator, annotator_id)
    if me is not None and me.excluded:
        raise QueueError(403, "your account is paused by the researcher")
    label = _label_of(session, pair_id, annotator_id)
    if label is None:
        raise QueueError(404, "no answer of yours on this pair")
    if label.excluded:  # set aside by the researcher: its pair was reopened, taking it back would count twice
        raise QueueError(409, "this answer was set aside by the researcher and cannot be changed")
    if (now - label.created_at).total_seconds() > window_s:
        raise QueueError(409, "too late to undo this answer")
    session.delete(label)
    serve = serve_of(session, pair_id, annotator_id)
    if serve is not None:  # a gold pair: handed to me again, nothing else to give back
        serve.shown_at, serve.until = now, now + timedelta(seconds=lease_s)
        session.add(serve)
        return
    session.exec(
        update(Pair)
        .where(Pair.id == pair_id, Pair.labels_count > 0)
        .values(labels_count=Pair.labels_count - 1)
    )
    session.exec(  # hold it for me again unless someone else took it meanwhile
        update(Pair)
        .where(Pair.id == pair_id, is_free(now))
        .values(reserved_by=annotator_id, reserved_until=now + timedelta(seconds=lease_s), shown_at=now)
    )


def release(session: Session, pair_id: str, annotator_id: int) -> bool:
    """Give back my reservation of a pair without answering (e.g. on logout)."""
    return (
        session.exec(
            update(Pair)
            .where(Pair.id == pair_id, Pair.reserved_by == annotator_id)
            .values(reserved_by=None, reserved_until=None)
        ).rowcount
        == 1
    )


def release_all(session: Session, annotator_id: int, now: datetime) -> int:
    """Give back every reservation of mine and end my live gold serves (I left the page, or logged out);
    returns how many were given back."""
    n = session.exec(update(Pair).where(Pair.reserved_by == annotator_id)
                     .values(reserved_by=None, reserved_until=None)).rowcount  # fmt: skip
    n += session.exec(update(GoldServe).where(GoldServe.annotator_id == annotator_id, GoldServe.until >= now)
                      .values(until=now - timedelta(seconds=1))).rowcount  # fmt: skip
    return n


def record_oracle_label(session: Session, pair_id: str, choice: str, spec: str, now: datetime) -> Label:
    """Store a scripted teacher's label (audit in "mixed" mode); does not count toward k."""
    if choice not in CHOICES:
        raise QueueError(400, f"choice must be one of {', '.join(CHOICES)}")
    label = Label(
        pair_id=pair_id, annotator_id=None, source="oracle", oracle_spec=spec, choice=choice, created_at=now
    )
    session.add(label)
    session.flush()
    return label


def labels_after(session: Session, run_id: str, after_id: int, settled_before: datetime) -> list[Label]:
    """Human labels of ``run_id`` with id > ``after_id`` created before ``settled_before``.

    For the human teacher: pass ``now - undo window`` so an answer is consumed only once it can no
    longer be taken back.
    """
    return list(
        session.exec(
            select(Label)
            .join(Pair, Pair.id == Label.pair_id)
            .where(
                Pair.run_id == run_id,
                Label.id > after_id,
                Label.source == "human",
                Label.created_at < settled_before,
            )
            .order_by(Label.id)
        ).scalars()
    )
