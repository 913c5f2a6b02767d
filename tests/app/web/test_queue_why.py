"""The empty labeling queue says why and when to look again (issue 12, data quality item 6)."""

from __future__ import annotations

from sqlalchemy import update
from sqlmodel import Session

from app.store.models import Annotator, Pair, Run
from tests.app.conftest import engine_of


def _set(app, model, where, **values):
    with Session(engine_of(app)) as s:
        s.exec(update(model).where(where).values(**values))
        s.commit()


def _why(client):
    r = client.get("/api/queue/why")
    assert r.status_code == 200 and r.headers["Retry-After"] == str(r.json["retry_after_s"])
    return r.json


def test_each_reason_in_turn(app, client_as, add_pairs, clock):
    ann, other = client_as(), client_as()
    assert _why(ann)["reason"] == "no_run"
    ids = add_pairs(2, ready=False)
    assert _why(ann) == {"reason": "rendering", "message": "2 pairs are being prepared; the first is ready "
                         "in a few seconds.", "retry_after_s": 2}  # fmt: skip
    _set(app, Pair, Pair.id.in_(ids), render_status="ready")
    first = other.get("/api/pairs/next").json["pair_id"]
    assert other.get(f"/api/pairs/next?exclude={first}").status_code == 200  # the page preloads a second
    assert ann.get("/api/pairs/next").status_code == 204  # the other annotator holds both
    assert _why(ann)["reason"] == "held" and "2 pairs are left with other annotators" in _why(ann)["message"]
    _set(app, Pair, Pair.id.in_(ids), labels_count=1)  # both answered
    # The learner's heartbeat: at step 1,000, next session at 1,400, 20 steps/s -> 20 s + render lead.
    _set(app, Run, Run.id == "run1", env_steps=1000, next_ask_step=1400, steps_per_s=20.0, updated_at=clock.now)
    why = _why(ann)
    assert why == {"reason": "training", "message": "The learner is training; next pairs in about 23 s.",
                   "retry_after_s": 11}  # fmt: skip
    _set(app, Run, Run.id == "run1", steps_per_s=0.0)
    assert _why(ann)["reason"] == "fitting"  # no steps between two beats: a reward fit is running
    _set(app, Run, Run.id == "run1", next_ask_step=None, labels_used=100)
    assert _why(ann)["reason"] == "budget"
    clock.advance(120)
    assert _why(ann) == {"reason": "learner_down", "message": "The learner has not reported for 120 s; new "
                         "pairs come once it runs again.", "retry_after_s": 30}  # fmt: skip
    _set(app, Annotator, Annotator.name == ann.account.name, excluded=True)
    assert _why(ann)["reason"] == "excluded"


def test_oracle_runs_never_explain_an_empty_queue(app, client_as, add_pairs):
    add_pairs(1, ready=False)
    _set(app, Run, Run.id == "run1", teacher="oracle")
    assert _why(client_as())["reason"] == "no_run"


def test_why_needs_a_login(app):
    assert app.test_client().get("/api/queue/why").status_code == 401
