"""Blueprint: the researcher area — runs, teacher switch, live plots, pseudo-labels, agreement, data."""

from __future__ import annotations

import io
from datetime import timedelta

from flask import (
    Blueprint,
    Response,
    abort,
    current_app,
    jsonify,
    render_template,
    request,
    stream_with_context,
)
from sqlmodel import Session

from app.config import Settings
from app.store import agreement, db, gold, runs, users
from app.store.datasets import ImportFailed, export_lines, import_jsonl
from app.store.models import LABEL_SOURCES, Pair, Run
from app.store.queries import QueueError
from app.web import auth
from app.web.inputs import float_in, int_arg, int_in, json_body
from learner.names import ENV_NAMES, LOOP_METHODS

bp = Blueprint("research", __name__)

#: Largest label budget a run may ask for.
MAX_BUDGET = 1_000_000


@bp.before_request
@auth.role_required("researcher")
def _researchers_only():
    """Every route of this blueprint is for researchers (the login guard already ran)."""
    return None


def _settings() -> Settings:
    return current_app.config["PREFLAB"]


def _refused(exc: QueueError):
    abort(exc.status, exc.message)


@bp.get("/research")
def dashboard():
    """The dashboard page; its script polls the JSON routes below."""
    return render_template("research/dashboard.html", user=auth.current_user(), envs=ENV_NAMES, methods=LOOP_METHODS)


@bp.get("/api/runs")
def list_runs():
    """All runs (contract shape)."""
    return jsonify([runs.run_public(r) for r in runs.list_runs(db.session())])


@bp.post("/api/runs")
def create_run():
    """Add a run in status ``created``: ``{"env", "method", "teacher", "budget", "config", "instruction"}``."""
    body = json_body()
    env, method = body.get("env"), body.get("method")
    budget, config = int_in(body.get("budget", 0), "budget", 0, MAX_BUDGET), body.get("config", {})
    if env not in ENV_NAMES:
        abort(400, f"env must be one of {', '.join(ENV_NAMES)}")
    if method not in LOOP_METHODS:
        abort(400, f"method must be one of {', '.join(LOOP_METHODS)}")
    if not isinstance(config, dict):
        abort(400, "config must be an object")
    try:
        run = db.write(runs.create_run, env, method, body.get("teacher", "human"), budget, config,
                       _settings().clock(), instruction=body.get("instruction"))  # fmt: skip
    except QueueError as exc:
        _refused(exc)
    return jsonify(runs.run_public(run)), 201


@bp.post("/api/runs/<run_id>/<action>")
def run_action(run_id: str, action: str):
    """``start`` / ``stop`` a run (sets its status; the supervisor reacts)."""
    if action not in runs.TRANSITIONS:
        abort(404, "unknown action")
    try:
        run = db.write(runs.change_status, run_id, action, _settings().clock(), _settings().max_running_runs)
    except QueueError as exc:
        _refused(exc)
    return jsonify(runs.run_public(run))


@bp.put("/api/runs/<run_id>/teacher")
def run_teacher(run_id: str):
    """Switch the teacher: ``{"teacher": "human|oracle|mixed", "audit_fraction": 0.1}``."""
    body = json_body()
    teacher, fraction = body.get("teacher"), body.get("audit_fraction")
    if fraction is not None:
        fraction = float_in(fraction, "audit_fraction", 0.0, 1.0)
    if not isinstance(teacher, str):
        abort(400, "teacher must be a string")
    try:
        run = db.write(runs.set_teacher, run_id, teacher, _settings().clock(), fraction)
    except QueueError as exc:
        _refused(exc)
    return jsonify(runs.run_public(run))


@bp.put("/api/runs/<run_id>/labeling")
def run_labeling(run_id: str):
    """How this run is labeled: ``{"instruction": "…" (empty: the env's default), "watch_first": bool,
    "gold_first", "gold_pass", "gold_rate", "gold_margin"}`` (any subset)."""
    body = json_body()
    given = {k: body[k] for k in ("instruction", "watch_first", *runs.GOLD_SETTINGS) if k in body}
    try:
        run = db.write(runs.set_labeling, run_id, _settings().clock(), **given)
    except QueueError as exc:
        _refused(exc)
    return jsonify(runs.run_public(run))


@bp.get("/api/runs/<run_id>/metrics")
def run_metrics(run_id: str):
    """Learning-curve points after ``?after=<id>``."""
    after = int_arg("after", 0, 2**62, 0)
    return jsonify(runs.metrics_after(db.session(), run_id, after))


@bp.get("/api/runs/<run_id>/pseudo")
def run_pseudo(run_id: str):
    """Pseudo-labeling rounds (confidence histograms, how many passed)."""
    return jsonify(runs.pseudo_rounds(db.session(), run_id))


@bp.get("/api/agreement")
def run_agreement():
    """Inter-annotator agreement and agreement with the oracle (``?run=<id>`` optional), and per annotator
    their gold accuracy, qualification on that run and whether they are excluded."""
    sess = db.session()
    run_id = request.args.get("run")
    run = sess.get(Run, run_id) if run_id else None
    summary = agreement.agreement(agreement.label_rows(sess, run_id))
    s = _settings()
    golds = gold.annotator_gold(sess, run, s.clock() - timedelta(seconds=s.undo_seconds))  # judged as assign judges
    rows = {r["annotator"]: r for r in summary["annotators"]}
    for name, g in golds.items():
        row = rows.setdefault(name, {"annotator": name, "labels": 0, "peer_agreement": None,
                                     "oracle_agreement": None, "oracle_checked": 0, "skip_rate": None,
                                     "left_rate": None, "median_response_ms": None})  # fmt: skip
        row.update({k: v for k, v in g.items() if k != "id"})
    # "Labels" is every answer the person gave (as "Today" and the export count them); agreement and the
    # rates above are over the preference answers on ordinary pairs only
    for name, n in agreement.answers_per_annotator(sess, run_id).items():
        if name in rows:
            rows[name]["labels"] = n
    summary["annotators"] = [rows[n] for n in sorted(rows)]
    return jsonify(summary)


@bp.post("/api/annotators/<name>/<action>")
def exclude_annotator(name: str, action: str):
    """``exclude`` an annotator (their labels stop reaching learners, RELIABILITY 30) or ``include`` them."""
    if action not in ("exclude", "include"):
        abort(404)
    try:
        result = db.write(users.set_excluded, name, action == "exclude")
    except LookupError as exc:
        abort(404, str(exc))
    return jsonify(result)


@bp.post("/api/runs/<run_id>/retest/<name>")
def retest(run_id: str, name: str):
    """Give an annotator fresh check pairs on a run (after failing them, or to check again): only the
    answers on those decide."""
    try:
        return jsonify(db.write(gold.retest, run_id, name, _settings().clock()))
    except LookupError as exc:
        abort(404, str(exc))


@bp.post("/api/runs/<run_id>/let-in/<name>")
def let_in(run_id: str, name: str):
    """Let an annotator who failed a run's checks label it (their later answers count)."""
    try:
        return jsonify(db.write(gold.let_in, run_id, name, _settings().clock()))
    except LookupError as exc:
        abort(404, str(exc))


@bp.post("/api/runs/<run_id>/gold")
def mark_gold(run_id: str):
    """Mark a pair of the run as gold: ``{"pair_id", "answer": "left"|"right"}`` in the learner's order."""
    body = json_body()
    pair_id, answer = body.get("pair_id"), body.get("answer")
    if not isinstance(pair_id, str) or not isinstance(answer, str):
        abort(400, "pair_id and answer must be strings")
    pair = db.session().get(Pair, pair_id)
    if pair is None or pair.run_id != run_id:
        abort(404, "no such pair in this run")
    try:
        made = db.write(lambda s: gold.make_gold(s, s.get(Pair, pair_id), answer, _settings().clock(),
                                                 "researcher").id)  # fmt: skip
    except ValueError as exc:
        abort(400, str(exc))
    return jsonify({"gold_pair_id": made, "pair_id": pair_id, "answer": answer}), 201


@bp.post("/api/users")
def add_user():
    """Create an account ``{"name", "role"}``; the answer carries its password, once."""
    body = json_body()
    name, role = body.get("name"), body.get("role", "annotator")
    if not isinstance(name, str) or not isinstance(role, str):
        abort(400, "name and role must be strings")
    me = auth.current_user()
    if role == "researcher" and not (me is not None and me.admin):
        abort(403, "only the first researcher (an admin) may create researchers")
    try:
        password = db.write(users.create_user, name, role)
    except ValueError as exc:
        abort(409 if "exists" in str(exc) else 400, str(exc))
    return jsonify({"name": name, "role": role, "password": password}), 201


@bp.get("/export.jsonl")
def export():
    """Stream labeled pairs as JSONL (``?run=<id>&source=human|oracle``)."""
    run_id, source = request.args.get("run") or None, request.args.get("source") or None
    if source is not None and source not in LABEL_SOURCES:
        abort(400, f"source must be one of {', '.join(LABEL_SOURCES)}")
    engine = db.engine()

    def generate():
        with Session(engine) as s:
            yield from export_lines(s, run_id, source)

    headers = {"Content-Disposition": 'attachment; filename="preflab-labels.jsonl"'}
    return Response(stream_with_context(generate()), mimetype="application/x-ndjson", headers=headers)


@bp.post("/import")
def import_():
    """Import JSONL (raw body or a ``file`` upload): 201 with counts, 400 with line errors, 413 too big."""
    upload = request.files.get("file")
    data = upload.read() if upload is not None else request.get_data()
    try:
        result = import_jsonl(db.engine(), lambda: io.BytesIO(data))  # lines one at a time, read twice
    except ImportFailed as exc:
        body = {"error": str(exc), "errors": [{"line": n, "message": m} for n, m in exc.errors]}
        return jsonify(body), 400
    return jsonify(
        {"pairs_added": result.pairs_added, "labels_added": result.labels_added, "lines": result.lines}
    ), 201
