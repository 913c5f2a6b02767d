"""Blueprint: the annotator's labeling page and its JSON API (thin views over ``app.store.queries``)."""

from __future__ import annotations

from flask import Blueprint, abort, current_app, jsonify, render_template, request

from app.config import Settings, iso_z
from app.store import assign, db, gold, history, progress, queries, queue_status
from app.store.handout import Handout, handout
from app.store.instructions import instruction_of
from app.store.models import Pair, Run
from app.web.auth import current_user
from app.web.inputs import int_arg, int_in, json_body
from app.web.media import pair_clip_urls

#: Longest answer time stored (a day); the server's own measure caps the page's anyway.
MAX_RESPONSE_MS = 86_400_000

bp = Blueprint("annotate", __name__)


def _settings() -> Settings:
    return current_app.config["PREFLAB"]


def _me() -> int:
    user = current_user()
    assert user is not None and user.id is not None  # the login guard ran first
    return user.id


def _swapped(pair_id: str) -> bool:
    return queries.shown_swapped(_settings().secret_key, _me(), pair_id)


def _shown(pair_id: str, choice: str) -> str:
    """A choice in the learner's order as the side it was shown on to me."""
    return queries.SWAP_CHOICE[choice] if _swapped(pair_id) else choice


def pair_public(pair: Pair | Handout, fps: int, reserved_until=None) -> dict:
    """What an annotator may see of a pair: clips (in the order shown to them, under names of their own),
    timing and until when it is theirs; never rewards, metadata or whether the sides were swapped."""
    return {
        "pair_id": pair.id,
        **pair_clip_urls(_settings().secret_key, _me(), pair),
        "segment_length": pair.segment_length,
        "fps": pair.fps or fps,
        "reserved_until": iso_z(reserved_until) if reserved_until else None,
    }


def _held(session, pair: Handout | None, annotator_id: int) -> tuple[Handout | None, object]:
    """``(pair, until when it is mine)``, read in the write that handed it to me: its reservation, or for a
    gold pair my serve of it (one meaning for both: RELIABILITY 32)."""
    if pair is None or pair.gold_answer is None:
        return pair, pair.reserved_until if pair is not None else None
    serve = gold.serve_of(session, pair.id, annotator_id)
    return pair, serve.until if serve is not None else None


def _next_held(session, annotator_id: int, *args) -> tuple[Handout | None, object, dict]:
    """The next pair, until when it is mine and its task, read in the transaction that handed it out (the
    run was loaded there already: no statement more)."""
    pair, run = assign.next_pair(session, annotator_id, *args)
    pair, until = _held(session, pair, annotator_id)
    return pair, until, _task(pair, run) if pair is not None else {}


def _undo_held(session, pair_id: str, annotator_id: int, *args) -> tuple[Handout | None, object, dict]:
    queries.undo_label(session, pair_id, annotator_id, *args)
    session.flush()  # the undo's ORM changes, before the Core read of the pair below
    pair, until = _held(session, handout(session, pair_id), annotator_id)
    return pair, until, _task(pair, session.get(Run, pair.run_id))


@bp.get("/")
def page():
    """The labeling page."""
    s = _settings()
    return render_template("annotate/label.html", user=current_user(), undo_seconds=s.undo_seconds)


@bp.get("/api/pairs/next")
@db.writes
def next_pair():
    """Reserve and describe the next pair for me (200), or 204 when the queue is empty."""
    s = _settings()
    exclude = tuple(x for x in request.args.get("exclude", "").split(",") if x)[:8]
    pair, until, task = db.write(_next_held, _me(), s.clock(), s.lease_seconds, exclude, s.secret_key,
                                 s.undo_seconds)  # fmt: skip
    if pair is None:
        return "", 204
    return jsonify({**pair_public(pair, s.clip_fps, until), **task})


def _task(pair: Handout, run: Run | None) -> dict:
    """The env, its instruction and whether answers wait for both clips: what the page needs besides clips."""
    return {"env": pair.env, "instruction": instruction_of(run, pair.env),
            "watch_first": run is None or run.watch_first is not False}  # fmt: skip


@bp.get("/api/queue/why")
def why_empty():
    """Why the queue is empty for me and when to ask again (``reason``, ``message``, ``retry_after_s``)."""
    s = _settings()
    why = queue_status.why_empty(db.session(), _me(), s.clock(), s.undo_seconds)
    body = {"reason": why.reason, "message": why.message, "retry_after_s": why.retry_after_s}
    if why.failed_run is not None:  # the checks are over and final: what each expected, as shown to me
        body["checks"] = [{**pair_public(pair, s.clip_fps), "you": _shown(pair.id, label.choice),
                           "expected": _shown(pair.id, pair.gold_answer)}
                          for pair, label in gold.check_answers(db.session(), _me(), why.failed_run)]  # fmt: skip
    resp = jsonify(body)
    resp.headers["Retry-After"] = str(why.retry_after_s)
    return resp


@bp.post("/api/pairs/<pair_id>/label")
@db.writes
def label(pair_id: str):
    """Store my answer: 201 once committed; 400 bad choice, 404 unknown pair, 409 repeat/reserved."""
    s = _settings()
    body = json_body()
    choice = body.get("choice")
    client_ms = body.get("response_ms")
    if not isinstance(choice, str):
        abort(400, "choice must be a string")
    if client_ms is not None:
        client_ms = int_in(client_ms, "response_ms", 0, MAX_RESPONSE_MS)
    try:
        label_id = db.write(queries.submit_label, pair_id, _me(), choice, s.clock(), client_ms, _swapped(pair_id))
    except queries.QueueError as exc:
        abort(exc.status, exc.message)
    # The answer echoes what the person pressed; the stored choice is in the learner's order.
    return jsonify({"pair_id": pair_id, "choice": choice, "label_id": label_id}), 201


@bp.post("/api/pairs/<pair_id>/undo")
@db.writes
def undo(pair_id: str):
    """Take back my last answer on this pair within the undo window; the pair is mine again."""
    s = _settings()
    try:
        pair, until, task = db.write(_undo_held, pair_id, _me(), s.clock(), s.undo_seconds, s.lease_seconds)
    except queries.QueueError as exc:
        abort(exc.status, exc.message)
    return jsonify({**pair_public(pair, s.clip_fps, until), **task})  # the task line stays


@bp.post("/api/pairs/release")
def release_mine():
    """Give back every pair held for me (the page leaving: ``pagehide``), so nobody waits for the lease."""
    s = _settings()
    n = db.write(queries.release_all, _me(), s.clock())
    return jsonify({"released": n})


@bp.get("/api/me/history")
def my_history():
    """My last answers, newest first: when, what I pressed (as shown to me), both clips as shown, and
    whether I may still change it (undo window); plus today's summary."""
    s = _settings()
    limit = int_arg("limit", 1, 50, 10)
    sess = db.session()
    items = []
    for lab, pair, pressed, can_change in history.recent_answers(sess, _me(), s.clock(), s.undo_seconds, limit):
        # An answered pair is nobody's reservation: the same null for every pair (RELIABILITY 32).
        items.append({**pair_public(pair, s.clip_fps),
                      "answered_at": iso_z(lab.created_at), "choice": pressed, "response_ms": lab.response_ms,
                      "can_change": can_change})  # fmt: skip
    return jsonify({"answers": items, "today": history.today_summary(sess, _me(), s.clock())})


@bp.get("/api/me/progress")
def my_progress():
    """My answers today and in all, and how many pairs are left for me (counted up to 1,000)."""
    p = progress.progress(db.session(), _me(), _settings().clock())
    body = {"done_today": p.done_today, "done_total": p.done_total, "queue_left": p.queue_left}
    if p.queue_left_more:
        body["queue_left_more"] = True  # more than queue_left: the page shows "1000+"
    return jsonify(body)
