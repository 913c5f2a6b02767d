"""Blueprint: the research view — what the reward model believes about each pair, and the review of labels.

Researchers only (every route, as ``app.web.research``): the per-step reward strips and P of a pair
(``app.store.beliefs.pair_view``), one page of a run's answers sorted by model–person disagreement or
ensemble spread (``app.store.review``), excluding one answer (``app.store.users.exclude_label``), the clips of
an oracle pair on request (``app.store.research_clips``) and the pseudo-label sample of the newest or an
earlier kept fit (``app.store.pseudo``). Making a pair gold from a row is ``POST /api/runs/<run_id>/gold`` of
the research blueprint.
"""

from __future__ import annotations

from flask import Blueprint, abort, jsonify, render_template, request
from sqlalchemy import select

from app.store import beliefs, db, pseudo, research_clips, review, runs, users
from app.store.models import Annotator
from app.web import auth
from app.web.inputs import int_arg

bp = Blueprint("review", __name__)


@bp.before_request
@auth.role_required("researcher")
def _researchers_only():
    """Every route of this blueprint is for researchers (the login guard already ran)."""
    return None


@bp.get("/research/review")
def review_page():
    """The review page of a run's labels (``?run=<id>``; default: the newest run)."""
    all_runs = runs.list_runs(db.session())
    run_id = request.args.get("run") or (all_runs[0].id if all_runs else "")
    return render_template("research/review.html", user=auth.current_user(), run_id=run_id,
                           run_ids=[r.id for r in all_runs], sorts=review.SORTS)  # fmt: skip


@bp.get("/research/pairs/<pair_id>")
def pair_page(pair_id: str):
    """One pair's clips with the model's per-step reward under each and every answer given on it."""
    return render_template("research/pair.html", user=auth.current_user(), pair_id=pair_id)


@bp.get("/api/review/<run_id>")
def review_rows(run_id: str):
    """One page of the run's answers: ``?sort=disagreement|spread|p_left|annotator|created&order=desc|asc
    &annotator=<name|oracle>&gold=any|yes|no&page=N&per_page=M``."""
    order = request.args.get("order", "desc")
    if order not in ("asc", "desc"):
        abort(400, "order must be asc or desc")
    try:
        rq = review.ReviewQuery(
            run_id, request.args.get("sort", "disagreement"), order == "desc", request.args.get("annotator") or None,
            request.args.get("gold", "any"), int_arg("page", 1, 1_000_000, 1),
            int_arg("per_page", 1, review.MAX_PER_PAGE, 50),
        )  # fmt: skip
    except ValueError as exc:
        abort(400, str(exc))
    sess = db.session()
    return jsonify({**review.review(sess, rq), "annotators": review.annotators_of(sess, run_id)})


@bp.get("/api/review/pairs/<pair_id>")
def pair_beliefs(pair_id: str):
    """The pair view's data (``app.store.beliefs.pair_view``) with the clips' researcher URLs."""
    sess = db.session()
    names = dict(sess.exec(select(Annotator.id, Annotator.name)).all())
    view = beliefs.pair_view(sess, pair_id, names)
    if view is None:
        abort(404, "no such pair")
    return jsonify(_clip_urls(view))


@bp.post("/api/review/pairs/<pair_id>/render")
def render_pair(pair_id: str):
    """Queue the clips of a pair nobody labels (an oracle run's) for the render workers: 202."""
    try:
        return jsonify(db.write(research_clips.request_render, pair_id)), 202
    except LookupError as exc:
        abort(404, str(exc))
    except ValueError as exc:
        abort(409, str(exc))


@bp.get("/api/review/<run_id>/pseudo")
def pseudo_labels(run_id: str):
    """A pseudo-label sample (``app.store.pseudo.pseudo_view``) with the clips' researcher URLs: ``?fit=N`` one of
    the kept fits (``fits``, newest first; ``keep_fits`` of them are kept), else the newest. A fit not kept: 404."""
    fit = int_arg("fit", 1, 2**31 - 1, 0) or None
    sess = db.session()
    fits = pseudo.pseudo_fits(sess, run_id)
    if fit is not None and fit not in {f["fit"] for f in fits}:
        abort(404, f"fit {fit}'s pseudo-label sample is not kept: a run keeps its newest {pseudo.KEEP_SAMPLE_FITS}")
    view = pseudo.pseudo_view(sess, run_id, fit)
    for row in view["pairs"]:
        _clip_urls(row)
    return jsonify({**view, "fits": fits, "keep_fits": pseudo.KEEP_SAMPLE_FITS})


def _clip_urls(view: dict) -> dict:
    """``left_clip`` / ``right_clip`` file names as the researchers' ``left_url`` / ``right_url``."""
    for side in ("left", "right"):
        name = view.pop(f"{side}_clip")
        view[f"{side}_url"] = f"/media/{name}" if name else None
    return view


@bp.post("/api/labels/<int:label_id>/exclude")
def exclude_label(label_id: int):
    """Exclude one answer: kept and flagged, the learner told if it had it; a person's reopens its pair, an oracle
    run's is answered to the learner as a skip (``answered_as_skip``). 409 for a gold pair's answer."""
    try:
        return jsonify(db.write(users.exclude_label, label_id))
    except LookupError as exc:
        abort(404, str(exc))
    except ValueError as exc:
        abort(409, str(exc))
