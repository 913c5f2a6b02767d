"""Blueprint: labeling campaigns on the researcher dashboard — the campaign panel's numbers, and a pairs file
uploaded to make a campaign (the same checks and one-line errors as ``preflab campaign new``)."""

from __future__ import annotations

import tempfile
from datetime import timedelta
from pathlib import Path

from flask import Blueprint, abort, current_app, jsonify, request
from werkzeug.utils import secure_filename

from app.store import db
from app.store.campaign_import import import_campaign
from app.store.campaign_progress import campaign_progress
from app.store.campaigns import MAX_K, CampaignConfig, CampaignError, check_file
from app.store.models import Run
from app.web import auth
from app.web.inputs import int_in

bp = Blueprint("campaigns", __name__)


@bp.before_request
@auth.role_required("researcher")
def _researchers_only():
    """Every route here is for researchers (the login guard already ran)."""
    return None


@bp.get("/api/runs/<run_id>/campaign")
def panel(run_id: str):
    """The campaign panel: pairs with labels / with k / left, labels per hour, ETA, agreement, κ, annotators."""
    run = db.session().get(Run, run_id)
    if run is None or not run.campaign:
        abort(404, "no such campaign")
    s = current_app.config["PREFLAB"]
    settled = s.clock() - timedelta(seconds=s.undo_seconds)  # gold judged as the queue judges it
    return jsonify(campaign_progress(db.session(), run, s.clock(), settled))


@bp.post("/api/campaigns")
def upload():
    """A multipart ``file`` (a pairs file) with form fields ``env``, ``k`` and optional ``gold`` (qualifying
    gold pairs; 0: none) and ``run_id``: 201 with the campaign, or 400 with one line naming the bad line
    (nothing written). Checking loads every state into the simulator; the request waits for the import."""
    upload_file, form = request.files.get("file"), request.form
    if upload_file is None or not upload_file.filename:
        abort(400, "choose a pairs file (.jsonl or .jsonl.gz) to upload")
    k = _int(form.get("k") or "3", "k", 1, MAX_K)
    gold = _int(form["gold"], "gold", 0, 50) if form.get("gold") else None
    name = secure_filename(upload_file.filename) or "pairs.jsonl"
    with tempfile.TemporaryDirectory(prefix="preflab-upload-") as tmp:
        path = Path(tmp) / name
        upload_file.save(path)
        try:
            cfg = CampaignConfig(env=form.get("env", ""), k=k, run_id=form.get("run_id") or None, gold_first=gold)
            checked = check_file(path, cfg.env)
            settings = current_app.config["PREFLAB"]
            result = import_campaign(db.engine(), checked, cfg, settings.clock())
        except CampaignError as exc:  # the messages name the file: the upload's name, not the temp path
            abort(400, str(exc).replace(str(path), name))
    return jsonify({"run_id": result.run_id, "created": result.created, "pairs_added": result.pairs_added,
                    "pairs_present": result.pairs_present, "lines": result.lines}), 201  # fmt: skip


def _int(text: str, name: str, lo: int, hi: int) -> int:
    """A form field as an int in [lo, hi]; 400 otherwise."""
    try:
        value = int(text)
    except ValueError:
        value = None
    return int_in(value, name, lo, hi)
