"""Gold pairs: pairs with a known answer that qualify new annotators and keep measuring everyone.

A gold pair is a copy of one of the run's pairs (same payload and clips, ``gold_answer`` set,
``gold_of`` naming the original) with ``labels_wanted = 0``, so the ordinary queue and the learner never
see it. Gold pairs come from the simulator's true return when one clip is clearly better
(``Run.gold_margin``) or from a researcher who marks a pair. Each annotator is handed a gold pair through
a ``GoldServe`` row of their own, since everyone answers the same gold pairs.

Qualification per run: the first ``Run.gold_first`` pairs an annotator gets there are gold; their labels
count once ``Run.gold_pass`` of those are right, and afterwards gold pairs keep coming at ``gold_rate``
(``qualification`` says what happens while a run has fewer gold pairs than that).

The gate holds against someone who answers blindly and looks at what the API tells them (RELIABILITY
32): a gold answer counts toward qualification and gold accuracy only once its undo window has closed
(``settled_before``), so reading one's standing and then undoing teaches nothing that can still be used;
every annotator meets the run's gold pairs in a keyed order of their own (``serve_gold``), under clip
URLs of their own (``app.web.media``), and a gold serve that ran out takes no answer.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import and_, exists, func, or_, select, update
from sqlalchemy.orm import aliased
from sqlmodel import Session

from app.store.handout import Handout, handout
from app.store.models import PSEUDO_TEACHER, Annotator, GoldServe, Label, LetIn, Pair, Retest, Run
from app.store.payload import decode_payload
from learner.names import METAWORLD_ENVS

GOLD_ANSWERS = ("left", "right")
#: Automatic gold needs the better clip to earn at least this share of the most a step can earn (1 in
#: DeepMind Control, 10 in Meta-World): two clips of a fallen walker differ in reward, not in anything a
#: person can judge.
MIN_BEST_SHARE = 0.1
#: Automatic gold: a run's ready pairs are looked through at most this often, the newest this many.
SCAN_EVERY_S = 10.0
SCAN_LIMIT = 2000


def aware(t: datetime) -> datetime:
    """``t`` as an aware UTC datetime."""
    return t if t.tzinfo is not None else t.replace(tzinfo=timezone.utc)  # SQLite hands back naive UTC


@dataclass(frozen=True)
class Qualification:
    """Where an annotator stands on one run: ``qualifying``, ``passed`` or ``failed``."""

    status: str  # off | qualifying | pending | passed | failed | provisional
    answered: int
    right: int
    needed: int  # right answers needed among ``first``
    first: int


def true_returns(pair: Pair) -> tuple[float, float] | None:
    """The true returns of the two clips (from the learner's metadata, else the payload); None if unknown."""
    meta = pair.meta or {}
    if "return_left" in meta and "return_right" in meta:
        return float(meta["return_left"]), float(meta["return_right"])
    arrays = decode_payload(pair.payload)
    if "left_true_rewards" not in arrays or "right_true_rewards" not in arrays:
        return None
    return float(arrays["left_true_rewards"].sum()), float(arrays["right_true_rewards"].sum())


def relative_margin(returns: tuple[float, float]) -> float:
    """(R_left - R_right) / (|R_left| + |R_right|): +1 left far better, -1 right, 0 a toss-up."""
    left, right = returns
    scale = abs(left) + abs(right)
    return 0.0 if scale == 0 else (left - right) / scale


def judgeable(returns: tuple[float, float], env: str, steps: int, margin: float) -> str | None:
    """The answer a person could be held to ("left" / "right"): a clear relative gap (``margin``) and a
    better clip that is not degenerate (``MIN_BEST_SHARE``); None otherwise."""
    m = relative_margin(returns)
    best_per_step = max(returns) / max(1, steps)
    floor = MIN_BEST_SHARE * (10.0 if env in METAWORLD_ENVS else 1.0)
    if abs(m) < margin or best_per_step < floor:
        return None
    return "left" if m > 0 else "right"


def gold_id_of(pair: Pair) -> str:
    """The gold copy's id: shaped like any pair id, so the page cannot tell a gold pair by its id."""
    return f"{pair.run_id[:12]}-{hashlib.sha256(f'gold:{pair.id}'.encode()).hexdigest()[:20]}"


def make_gold(session: Session, pair: Pair, answer: str, now: datetime, by: str) -> Pair:
    """Copy ``pair`` as a gold pair with ``answer`` (learner's order); ``by`` is "margin" or "researcher"."""
    if answer not in GOLD_ANSWERS:
        raise ValueError(f"a gold answer is one of {', '.join(GOLD_ANSWERS)}")
    if pair.gold_answer is not None:
        raise ValueError("that pair is a gold pair already")
    if (pair.meta or {}).get("teacher") == PSEUDO_TEACHER:
        raise ValueError("a pseudo-label's pair is for researchers only: it is never shown to annotators")
    if pair.render_status != "ready" or not pair.left_clip or not pair.right_clip:
        raise ValueError("only a pair whose clips are ready can be gold")
    gold_id = gold_id_of(pair)
    old = session.get(Pair, gold_id)
    if old is not None:  # marked again: the researcher's answer wins over an automatic one
        old.gold_answer, old.meta = answer, {**(old.meta or {}), "gold_by": by}
        session.add(old)
        return old
    copy = Pair(
        id=gold_id, run_id=pair.run_id, env=pair.env, segment_length=pair.segment_length,
        payload=pair.payload, tags=[*(pair.tags or []), "gold"],
        meta={**(pair.meta or {}), "teacher": "gold", "gold_by": by},
        created_at=now, render_status="ready", fps=pair.fps,
        left_clip=pair.left_clip, right_clip=pair.right_clip,
        left_clip_webm=pair.left_clip_webm, right_clip_webm=pair.right_clip_webm,
        labels_wanted=0, gold_answer=answer, gold_of=pair.id,
    )  # fmt: skip
    session.add(copy)
    session.flush()
    return copy


def gold_count(session: Session, run_id: str) -> int:
    return session.exec(
        select(func.count()).select_from(Pair).where(Pair.run_id == run_id, Pair.gold_answer.is_not(None))
    ).scalar_one()


def scan_due(run: Run, now: datetime) -> bool:
    """Whether the run's pairs may be looked through for automatic gold again (``SCAN_EVERY_S``)."""
    return run.gold_scan_at is None or (now - aware(run.gold_scan_at)).total_seconds() >= SCAN_EVERY_S


def ensure_gold(session: Session, run: Run, want: int, now: datetime, unseen_by: int | None = None) -> int:
    """Promote the run's clearest ready pairs a person could judge (``judgeable``) to gold until it has
    ``want`` (with ``unseen_by``, only pairs that annotator has not answered, so the new gold is new to
    them); returns how many gold pairs it has then."""
    have = gold_count(session, run.id)
    if have >= want:
        return have
    if not scan_due(run, now):
        return have  # looked a moment ago: the claims of a busy queue must not rescan it each time
    session.exec(update(Run).where(Run.id == run.id).values(gold_scan_at=now))  # run may be a RunView snapshot
    copied = select(Pair.gold_of).where(Pair.gold_of.is_not(None))
    where = [Pair.run_id == run.id, Pair.render_status == "ready", Pair.gold_answer.is_(None),
             Pair.labels_wanted > 0, Pair.id.not_in(copied)]  # fmt: skip
    if unseen_by is not None:
        where.append(~_answered_by(unseen_by, Pair.id))
    candidates = session.exec(  # ids and metadata only (payloads are large), the newest pairs only
        select(Pair.id, Pair.meta, Pair.segment_length).where(*where).order_by(Pair.created_at.desc()).limit(SCAN_LIMIT)
    ).all()
    scored = []
    for pair_id, meta, steps in candidates:
        meta = meta or {}
        if "return_left" not in meta or "return_right" not in meta:
            pair = session.get(Pair, pair_id)  # imported pairs: the payload has the true rewards
            returns = true_returns(pair) if pair is not None else None
        else:
            returns = float(meta["return_left"]), float(meta["return_right"])
        if returns is not None and (answer := judgeable(returns, run.env, steps, run.gold_margin)) is not None:
            scored.append((-abs(relative_margin(returns)), pair_id, answer))
    for _, pair_id, answer in sorted(scored)[: want - have]:
        make_gold(session, session.get(Pair, pair_id), answer, now, "margin")
        have += 1
    return have


def _since_retest(annotator_id: int, run_id: str):
    """SQL: the label was given at or after my last re-test on the run (true when there was none)."""
    retest = select(Retest.at).where(Retest.run_id == run_id, Retest.annotator_id == annotator_id).scalar_subquery()
    return or_(retest.is_(None), Label.created_at >= retest)


def _gold_answers(session: Session, annotator_id: int, run_id: str):
    """(label choice, gold answer, answered at) of my answers on the run's gold pairs since my last re-test
    there, oldest first."""
    return session.exec(
        select(Label.choice, Pair.gold_answer, Label.created_at)
        .join(Pair, Pair.id == Label.pair_id)
        .where(Label.annotator_id == annotator_id, Pair.run_id == run_id, Pair.gold_answer.is_not(None),
               _since_retest(annotator_id, run_id))
        .order_by(Label.id)
    ).all()  # fmt: skip


def _retested(session: Session, annotator_id: int, run_id: str) -> bool:
    return session.exec(
        select(Retest.id).where(Retest.run_id == run_id, Retest.annotator_id == annotator_id)
    ).first() is not None


def _unanswered_gold(annotator_id: int, run_id: str):
    return and_(Pair.run_id == run_id, unanswered_gold(annotator_id))


def unanswered_gold(annotator_id: int):
    """SQL: a gold pair (of any run) I have not answered, nor labeled the original of."""
    return and_(
        Pair.gold_answer.is_not(None), ~_answered_by(annotator_id, Pair.id), ~_answered_by(annotator_id, Pair.gold_of),
    )  # fmt: skip


def qualification(session: Session, annotator_id: int, run: Run, settled_before: datetime | None = None,
                  gold_pairs: int | None = None, let_in: bool | None = None) -> Qualification:  # fmt: skip
    """My standing on ``run``, judged on gold answers given before ``settled_before`` only (the end of the
    undo window: answers that can still change count for nothing; None: every answer). ``gold_pairs``
    (the run's gold count) and ``let_in`` (whether a researcher let me in): when the caller read them in
    this transaction already; None: asked here.

    ``off``: the run has fewer than ``gold_first`` gold pairs (automatic ones a person could judge, or
    marked by a researcher): nobody is held to a handful of doubtful checks; my labels count.
    ``qualifying``: fewer than ``gold_first`` gold answers, more gold to give me, the pass mark in reach.
    ``pending``: all the gold I can be given now is answered, some of it still inside its undo window.
    ``passed`` / ``failed``: after ``gold_first`` settled gold answers (failed as soon as the mark is out of
    reach).
    ``provisional``: the run has no more gold for me yet; judged on the answers there are at the same
    rate (none: unchecked), so labeling never deadlocks on a run that cannot make gold pairs. My labels
    count when passed or provisional.
    """
    first, needed = max(0, run.gold_first), min(max(0, run.gold_pass), max(0, run.gold_first))
    if first == 0:
        return Qualification("passed", 0, 0, 0, 0)
    if (gold_count(session, run.id) if gold_pairs is None else gold_pairs) < first:
        return Qualification("off", 0, 0, needed, first)
    if let_in is None:
        let_in = session.exec(
            select(LetIn.id).where(LetIn.run_id == run.id, LetIn.annotator_id == annotator_id)
        ).first() is not None
    if let_in:
        return Qualification("passed", 0, 0, needed, first)  # let in by a researcher
    given = _gold_answers(session, annotator_id, run.id)[:first]
    settled = [(c, g) for c, g, at in given if settled_before is None or aware(at) < settled_before]
    answered, right = len(settled), sum(choice == g for choice, g in settled)
    if right + (first - answered) < needed:
        return Qualification("failed", answered, right, needed, first)
    if answered >= first:
        return Qualification("passed", answered, right, needed, first)
    more = len(given) < first and session.exec(
        select(func.count()).select_from(Pair).where(_unanswered_gold(annotator_id, run.id))
    ).scalar_one()
    if more:
        return Qualification("qualifying", answered, right, needed, first)
    if len(given) > answered:  # the rest is decided once those answers can no longer be taken back
        return Qualification("pending", answered, right, needed, first)
    if _retested(session, annotator_id, run.id):
        # re-tested after failing: no gold left for me means waiting for new checks, never unchecked labels
        return Qualification("qualifying", answered, right, needed, first)
    if answered and right * first < needed * answered:
        return Qualification("failed", answered, right, needed, first)
    return Qualification("provisional", answered, right, needed, first)


def check_answers(session: Session, annotator_id: int, run: Run) -> list[tuple[Pair, Label]]:
    """My first ``gold_first`` gold answers on ``run`` with their pairs, oldest first: what a person who
    failed is shown (their answer and the expected one)."""
    rows = session.exec(
        select(Pair, Label).join(Label, Label.pair_id == Pair.id)
        .where(Label.annotator_id == annotator_id, Pair.run_id == run.id, Pair.gold_answer.is_not(None),
               _since_retest(annotator_id, run.id))
        .order_by(Label.id).limit(max(0, run.gold_first))
    ).all()  # fmt: skip
    return [(pair, label) for pair, label in rows]


def let_in(session: Session, run_id: str, name: str, now: datetime) -> dict:
    """Let the annotator ``name`` label ``run_id`` whatever their check answers; LookupError if unknown."""
    user = session.exec(select(Annotator).where(Annotator.name == name)).scalar_one_or_none()
    if user is None or session.get(Run, run_id) is None:
        raise LookupError(f"no annotator {name!r} or no run {run_id!r}")
    if session.exec(select(LetIn.id).where(LetIn.run_id == run_id, LetIn.annotator_id == user.id)).first() is None:
        session.add(LetIn(run_id=run_id, annotator_id=user.id, at=now))
        session.flush()
    return {"name": name, "run_id": run_id, "qualification": "passed"}


def retest(session: Session, run_id: str, name: str, now: datetime) -> dict:
    """Give the annotator ``name`` fresh checks on ``run_id``: their earlier check answers there no longer
    decide (a let-in is taken back), and gold pairs they have not seen are promoted if too few are left;
    LookupError if unknown. Returns their standing and how many unseen check pairs there are for them."""
    user = session.exec(select(Annotator).where(Annotator.name == name)).scalar_one_or_none()
    run = session.get(Run, run_id)
    if user is None or run is None:
        raise LookupError(f"no annotator {name!r} or no run {run_id!r}")
    for row in session.exec(select(LetIn).where(LetIn.run_id == run_id, LetIn.annotator_id == user.id)).scalars():
        session.delete(row)
    mine = select(Retest).where(Retest.run_id == run_id, Retest.annotator_id == user.id)
    row = session.exec(mine).scalar_one_or_none() or Retest(run_id=run_id, annotator_id=user.id)
    row.at = now
    session.add(row)
    session.flush()
    unseen = _unseen_gold(session, user.id, run_id)
    if unseen < run.gold_first:  # promote clear pairs this person has not answered, now (no scan wait)
        run.gold_scan_at = None
        ensure_gold(session, run, gold_count(session, run_id) + run.gold_first - unseen, now, user.id)
        unseen = _unseen_gold(session, user.id, run_id)
    return {"name": name, "run_id": run_id, "qualification": qualification(session, user.id, run).status,
            "fresh_checks": unseen}  # fmt: skip


def _unseen_gold(session: Session, annotator_id: int, run_id: str) -> int:
    unseen = select(func.count()).select_from(Pair).where(_unanswered_gold(annotator_id, run_id))
    return session.exec(unseen).scalar_one()


def live_serve_id(annotator_id, now, exclude):
    """SQL (a scalar subquery): the gold pair handed to me that I have not answered yet and whose serve
    has not run out, the oldest such serve first; NULL if none. Arguments are values or bind parameters
    (``app.store.assign`` builds its query once)."""
    return (
        select(GoldServe.pair_id)
        .where(GoldServe.annotator_id == annotator_id, GoldServe.until >= now, GoldServe.pair_id.not_in(exclude),
               ~_answered_by(annotator_id, GoldServe.pair_id))
        .order_by(GoldServe.shown_at, GoldServe.id)
        .limit(1)
        .scalar_subquery()
    )  # fmt: skip


def _answered_by(annotator_id: int, pair_id_column):
    return exists().where(and_(Label.pair_id == pair_id_column, Label.annotator_id == annotator_id))


def gold_order(seed: str, annotator_id: int, pair_id: str) -> bytes:
    """Where a gold pair stands in ``annotator_id``'s own order: a keyed hash, so no two people meet the
    gold pairs in the same order and nobody can work out another's."""
    return hmac.new(seed.encode(), f"gold-order:{annotator_id}:{pair_id}".encode(), hashlib.sha256).digest()


def serve_gold(
    session: Session, annotator_id: int, run_id: str, now: datetime, lease_s: int, exclude: tuple[str, ...] = (),
    seed: str = "",
) -> Handout | None:
    """Hand me a gold pair of ``run_id`` I have not answered (nor labeled the original of), the first in my
    keyed order (``gold_order``)."""
    ids = session.exec(
        select(Pair.id).where(_unanswered_gold(annotator_id, run_id), Pair.id.not_in(exclude))
    ).scalars().all()  # ids only: a run has at most a few hundred gold pairs
    if not ids:
        return None
    pair_id = min(ids, key=lambda pid: gold_order(seed, annotator_id, pid))
    until = now + timedelta(seconds=lease_s)
    serve = session.exec(
        select(GoldServe).where(GoldServe.pair_id == pair_id, GoldServe.annotator_id == annotator_id)
    ).scalar_one_or_none()
    if serve is None:
        serve = GoldServe(pair_id=pair_id, annotator_id=annotator_id, shown_at=now, until=until)
    else:
        serve.shown_at, serve.until = now, until
    session.add(serve)
    session.flush()
    return handout(session, pair_id)


def serve_of(session: Session, pair_id: str, annotator_id: int) -> GoldServe | None:
    """My serve of a gold pair (the gold pair's reservation), if it was handed to me."""
    return session.exec(
        select(GoldServe).where(GoldServe.pair_id == pair_id, GoldServe.annotator_id == annotator_id)
    ).scalar_one_or_none()


def gold_copy_answered(annotator_id: int):
    """SQL: I answered the gold copy of this (ordinary) pair, so I should not be shown it again. An
    uncorrelated subquery (the originals of my gold answers, a short list), evaluated once per query."""
    # Walks the gold copies (a few hundred at most, by their index) rather than my answers (which grow).
    mine = select(_COPY.gold_of).where(
        _COPY.gold_of.is_not(None),
        exists().where(Label.pair_id == _COPY.id, Label.annotator_id == annotator_id).correlate(_COPY),
    )
    return Pair.id.in_(mine)


_COPY = aliased(Pair, name="gold_copy")  # built once: constructing SQL expressions costs ~1 ms each


def annotator_gold(session: Session, run: Run | None, settled_before: datetime | None = None) -> dict[str, dict]:
    """Per annotator name: gold answers and how many were right (of ``run``, or of every run), whether
    they are excluded, and with a run their qualification status there (judged as ``qualification``
    judges it at ``settled_before``)."""
    q = (
        select(Annotator.id, Annotator.name, Annotator.excluded, Label.choice, Pair.gold_answer)
        .outerjoin(Label, Label.annotator_id == Annotator.id)
        .outerjoin(Pair, and_(Pair.id == Label.pair_id, Pair.gold_answer.is_not(None)))
        .where(Annotator.role == "annotator")
    )
    if run is not None:
        q = q.where(or_(Pair.run_id == run.id, Pair.id.is_(None)))
    out: dict[str, dict] = {}
    for aid, name, excluded, choice, answer in session.exec(q).all():
        row = out.setdefault(name, {"id": aid, "excluded": bool(excluded), "gold_answered": 0, "gold_right": 0})
        if answer is not None:
            row["gold_answered"] += 1
            row["gold_right"] += choice == answer
    for row in out.values():
        if run is not None:
            row["qualification"] = qualification(session, row["id"], run, settled_before).status
        row["gold_accuracy"] = row["gold_right"] / row["gold_answered"] if row["gold_answered"] else None
    return out
