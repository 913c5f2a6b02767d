"""The research view over HTTP (app/web/review.py): researchers see strips, P and the review; no annotator route
returns a strip, a P or a pseudo-label."""

from __future__ import annotations

import re

import numpy as np
import pytest
from sqlalchemy import select
from sqlmodel import Session

from app.store.models import Label, Pair, PseudoLabel, PseudoLabelRound, PseudoSample
from app.store.sql_sink import SQLSink
from app.web.media import clip_token
from learner.metrics import Beliefs, PseudoLabels
from learner.types import PairBatch, SegmentBatch
from tests.app.conftest import H, account_id, pair_arrays, shown_choice

#: Values planted in the beliefs and pseudo-labels: none of them may reach an annotator.
P_LEFT, P_STD, STRIP, PSEUDO_P, PSEUDO_ACC = 0.8642, 0.0731, 0.3701, 0.9876, 0.4321
TEACHER_P, STUDENT_P = 0.9135, 0.6248  # the watched sample's (its pairs rendered like any pair)
MARKERS = ("p_left", "p_std", "p_shown", "strip", "belief", "_mean", "_std", "pseudo", "disagreement",
           "true_reward", "0.864", "0.073", "0.370", "0.987", "0.432", "0.913", "0.624", "-ps-",
           "confidence", "p_teacher", "p_student", "agrees")  # fmt: skip


def pseudo_sample(n: int = 3, fit: int = 1) -> PseudoLabels:
    """A fit's sample of ``n`` pseudo-labels, the teacher wrong on the first (the simulator prefers right)."""
    rng = np.random.default_rng(7)
    arrays = [pair_arrays(rng) for _ in range(n)]

    def side(name: str) -> SegmentBatch:
        return SegmentBatch(*(np.stack([a[f"{name}_{k}"] for a in arrays]) for k in ("obs", "actions", "true_rewards")),
                            np.arange(n, dtype=np.int64), np.stack([a[f"{name}_states"] for a in arrays]))  # fmt: skip

    return PseudoLabels(PairBatch(side("left"), side("right")), np.full(n, TEACHER_P, np.float32),
                        np.full(n, TEACHER_P, np.float32), np.full(n, STUDENT_P, np.float32),
                        np.full(n, P_STD, np.float32), np.full((n, 2, H), STRIP, np.float32),
                        np.full((n, 2, H), STRIP, np.float32), np.array([0.0] + [1.0] * (n - 1), np.float32),
                        kept=30, candidates=90, round=1, fit=fit, env_step=900)  # fmt: skip


def render_all_pseudo(engine) -> list[str]:
    """Mark the sample's pairs rendered (clips a.mp4 / b.mp4), as a render worker would; returns their ids."""
    with Session(engine) as s:
        ids = list(s.exec(select(PseudoSample.pair_id)).scalars())
        for pid in ids:
            p = s.get(Pair, pid)
            p.render_status, p.left_clip, p.right_clip, p.fps = "ready", "a.mp4", "b.mp4", 30
        s.commit()
    return ids


def plant(engine, ids: list[str], run_id: str = "run1") -> None:
    """Beliefs of fit 1 about ``ids``, one pseudo-label round and a rendered pseudo-label sample, as the learner's
    sink writes them (and a render worker renders them)."""
    n = len(ids)
    SQLSink(engine, run_id).write_beliefs(Beliefs(
        ids, np.full((n, 2, H), STRIP, np.float32), np.full((n, 2, H), STRIP, np.float32),
        np.full(n, P_LEFT, np.float32), np.full(n, P_STD, np.float32), fit=1, env_step=900))  # fmt: skip
    with Session(engine) as s:
        rnd = PseudoLabelRound(run_id=run_id, round=1, n_candidates=10, n_passed=3, threshold=0.9, accuracy=PSEUDO_ACC)
        s.add(rnd)
        s.flush()
        s.add(PseudoLabel(round_id=rnd.id, segment_ref="1:2", prob_left=PSEUDO_P, passed=True))
        s.commit()
    SQLSink(engine, run_id).write_pseudo_labels(pseudo_sample())
    render_all_pseudo(engine)


def _path(rule, values: dict[str, str]) -> str:
    return re.sub(r"<(?:[^:>]+:)?([^>]+)>", lambda m: values.get(m.group(1), "x"), rule.rule)


def test_no_annotator_route_returns_a_strip_a_p_or_a_pseudo_label(app, client_as, add_pairs, engine, send):
    ids = add_pairs(3)
    plant(engine, ids)
    c = client_as("annotator")
    assert c.get("/api/pairs/next").status_code == 200  # one pair held: label, undo and history have content
    mine = [r for r in app.url_map.iter_rules() if not r.endpoint.startswith(("research.", "review."))]
    uid = account_id(app, c.account.name)
    values = {"pair_id": ids[0], "filename": "label.js", "name": "a.mp4",
              "token": clip_token("test-secret", uid, ids[0], "a", "mp4")}  # fmt: skip
    # An answer first (so history has it), taking it back and logging out last; every other route between.
    first, last = ["annotate.next_pair", "annotate.label"], ["annotate.undo", "annotate.release_mine", "auth.logout"]
    checked = set()
    for rule in sorted(mine, key=lambda r: (r.endpoint in last, (first + last).index(r.endpoint)
                                            if r.endpoint in first + last else 9, r.rule)):  # fmt: skip
        for method in sorted(rule.methods - {"HEAD", "OPTIONS"}):
            path = _path(rule, values)
            if rule.endpoint == "annotate.label":
                pid = c.get("/api/pairs/next").get_json()["pair_id"]
                path, body = f"/api/pairs/{pid}/label", {"choice": shown_choice("test-secret", uid, pid, "left")}
            else:
                body = {}
            r = send(c, path, body, method=method.lower())
            assert r.status_code < 500, (method, path)
            text = r.get_data(as_text=True) if r.mimetype.startswith(("text/", "application/json")) else ""
            r.close()  # static files and clips are streamed from open files
            assert not [m for m in MARKERS if m in text], (method, path)
            checked.add(rule.endpoint)
    annotate = {r.endpoint for r in app.url_map.iter_rules() if r.endpoint.startswith("annotate.")}
    assert annotate <= checked and len(annotate) >= 8


@pytest.mark.parametrize("path", ["/research/review", "/research/pairs/run1-p0001", "/api/review/run1",
                                  "/api/review/pairs/run1-p0001"])  # fmt: skip
def test_the_research_view_is_for_researchers_only(client_as, add_pairs, engine, path):
    ids = add_pairs(1)
    plant(engine, ids)
    r = client_as("annotator").get(path, headers={"Accept": "application/json"})
    assert r.status_code == 403 and "0.864" not in r.get_data(as_text=True)
    assert client_as("researcher").get(path).status_code == 200


def test_a_researcher_reviews_makes_gold_and_excludes_from_a_row(app, client_as, add_pairs, engine, send, rows):
    ids = add_pairs(2)
    ann = client_as("annotator")
    for _ in ids:
        pid = ann.get("/api/pairs/next").get_json()["pair_id"]
        assert send(ann, f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
    plant(engine, ids)
    res = client_as("researcher")
    page = res.get("/api/review/run1?sort=disagreement&per_page=10").get_json()
    assert page["total"] == 2 and page["annotators"] == [ann.account.name] and page["fit"] == 1
    row = page["rows"][0]
    y = {"left": 1.0, "right": 0.0}[row["choice"]]
    assert row["p_left"] == pytest.approx(P_LEFT, abs=1e-4)
    assert row["disagreement"] == pytest.approx(abs(P_LEFT - y), abs=1e-4)
    assert row["pressed"] == "left" and row["choice"] == ("right" if row["swapped"] else "left")
    view = res.get(f"/api/review/pairs/{row['pair_id']}").get_json()
    assert view["left_url"] == "/media/a.mp4" and view["belief"]["left_mean"] == [pytest.approx(STRIP, abs=1e-3)] * H
    assert len(view["true_reward"]["right"]) == H and view["labels"][0]["pressed"] == "left"
    # Make gold with that answer (the dashboard's route), then exclude that one answer.
    made = send(res, "/api/runs/run1/gold", {"pair_id": row["pair_id"], "answer": row["choice"]})
    assert made.status_code == 201
    gold = res.get("/api/review/run1?gold=yes").get_json()
    assert [r["pair_id"] for r in gold["rows"]] == [row["pair_id"]] and gold["rows"][0]["gold_answer"] == row["choice"]
    out = send(res, f"/api/labels/{row['label_id']}/exclude")
    assert out.status_code == 200 and out.get_json()["pair_reopened"] is True
    assert rows(Label, Label.excluded.is_(True)) == 1
    again = res.get("/api/review/run1").get_json()["rows"]
    assert next(r for r in again if r["label_id"] == row["label_id"])["excluded"] is True
    assert send(res, "/api/labels/999999/exclude").status_code == 404
    assert send(res, f"/api/labels/{row['label_id']}/exclude", csrf=False).status_code == 400
    with Session(engine) as s:
        oracle = Label(pair_id=ids[1], annotator_id=None, source="oracle", oracle_spec="x", choice="left")
        s.add(oracle)
        s.commit()
        oid = s.exec(select(Label.id).where(Label.source == "oracle")).scalar_one()
    assert send(res, f"/api/labels/{oid}/exclude").status_code == 409


def test_an_oracle_runs_answer_is_excluded_from_its_row_and_a_gold_pairs_is_refused(client_as, add_pairs, engine,
                                                                                     send):  # fmt: skip
    oracle_pid, human_pid = add_pairs(2)
    with Session(engine) as s:  # as the oracle teacher writes its pairs and answers
        p = s.get(Pair, oracle_pid)
        p.meta, p.labels_wanted, p.render_status = {**(p.meta or {}), "teacher": "oracle"}, 0, "imported"
        oracle = Label(pair_id=oracle_pid, annotator_id=None, source="oracle", oracle_spec="oracle", choice="left")
        audit = Label(pair_id=human_pid, annotator_id=None, source="oracle", oracle_spec="oracle", choice="left")
        s.add_all([oracle, audit])
        s.commit()
        oid, aid = oracle.id, audit.id
    res = client_as("researcher")
    by_id = {r["label_id"]: r for r in res.get("/api/review/run1").get_json()["rows"]}
    assert by_id[oid]["oracle_pair"] is True and by_id[aid]["oracle_pair"] is False and not by_id[oid]["excluded"]
    out = send(res, f"/api/labels/{oid}/exclude")
    assert out.status_code == 200
    assert out.get_json() == {"label_id": oid, "pair_id": oracle_pid, "excluded": True, "pair_reopened": False,
                              "answered_as_skip": True}  # fmt: skip
    assert next(r for r in res.get("/api/review/run1").get_json()["rows"] if r["label_id"] == oid)["excluded"]
    with Session(engine) as s:  # nothing reopened: nobody is ever asked an oracle pair
        p = s.get(Pair, oracle_pid)
        assert (p.labels_wanted, p.labels_count, p.render_status) == (0, 0, "imported")
    assert send(res, f"/api/labels/{oid}/exclude").status_code == 200  # again: nothing changes
    assert send(res, f"/api/labels/{aid}/exclude").status_code == 409  # a mixed run's audit never reached it
    assert send(client_as("annotator"), f"/api/labels/{oid}/exclude").status_code == 403
    # A gold pair's answer (oracle or person) only measures annotators: refused, and says why.
    assert send(res, "/api/runs/run1/gold", {"pair_id": human_pid, "answer": "left"}).status_code == 201
    with Session(engine) as s:
        gold = s.exec(select(Pair).where(Pair.gold_of == human_pid)).scalar_one()
        on_gold = Label(pair_id=gold.id, annotator_id=None, source="oracle", oracle_spec="oracle", choice="left")
        s.add(on_gold)
        s.commit()
        gid = on_gold.id
    refused = send(res, f"/api/labels/{gid}/exclude")
    assert refused.status_code == 409 and "gold" in refused.get_json()["error"]


def test_pseudo_label_pairs_are_never_offered_to_annotators(client_as, add_pairs, engine, send):
    (pid,) = add_pairs(1)
    plant(engine, [pid])  # three rendered pseudo-label pairs beside the one ordinary pair
    ann = client_as("annotator")
    assert ann.get("/api/me/progress").get_json()["queue_left"] == 1
    got = ann.get("/api/pairs/next").get_json()
    assert got["pair_id"] == pid and send(ann, f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
    assert ann.get("/api/pairs/next").status_code == 204  # ready pairs remain, none of them for people
    assert ann.get("/api/me/progress").get_json()["queue_left"] == 0
    why = ann.get("/api/queue/why").get_data(as_text=True)
    assert "being prepared" not in why and not [m for m in MARKERS if m in why]
    for ps in render_all_pseudo(engine):  # nor can one be answered by its id
        r = send(ann, f"/api/pairs/{ps}/label", {"choice": "left"})
        assert r.status_code in (404, 409) and not [m for m in MARKERS if m in r.get_data(as_text=True)]
    res = client_as("researcher")
    view = res.get("/api/review/run1/pseudo").get_json()
    assert (view["fit"], view["kept"], view["disagree"], view["agree"], view["rendered"]) == (1, 30, 1, 2, 3)
    first = view["pairs"][0]
    assert first["agrees"] is False and first["teacher_choice"] == "left" and first["truth"] == "right"
    assert first["left_url"] == "/media/a.mp4" and first["p_student"] == pytest.approx(STUDENT_P, abs=1e-4)
    made = send(res, "/api/runs/run1/gold", {"pair_id": first["pair_id"], "answer": "right"})
    assert made.status_code == 400 and "never shown to annotators" in made.get_json()["error"]
    assert client_as("annotator").get("/api/review/run1/pseudo").status_code == 403


def test_a_researcher_picks_an_earlier_fits_pseudo_labels(client_as, add_pairs, engine, send):
    from app.store.pseudo import KEEP_SAMPLE_FITS

    add_pairs(1)
    sink = SQLSink(engine, "run1")
    for fit in range(1, KEEP_SAMPLE_FITS + 3):  # two more fits than are kept: the first two are pruned
        sink.write_pseudo_labels(pseudo_sample(n=2 if fit == 4 else 3, fit=fit))
    res = client_as("researcher")
    newest = res.get("/api/review/run1/pseudo").get_json()
    kept = list(range(KEEP_SAMPLE_FITS + 2, 2, -1))
    assert newest["fit"] == kept[0] and newest["keep_fits"] == KEEP_SAMPLE_FITS
    assert [f["fit"] for f in newest["fits"]] == kept and all(f["disagree"] == 1 for f in newest["fits"])
    assert next(f for f in newest["fits"] if f["fit"] == 4)["pairs"] == 2
    older = res.get("/api/review/run1/pseudo?fit=4").get_json()
    assert older["fit"] == 4 and len(older["pairs"]) == 2 and older["fits"] == newest["fits"]
    assert not {r["pair_id"] for r in older["pairs"]} & {r["pair_id"] for r in newest["pairs"]}
    assert all(r["belief"]["fit"] == 4 for r in older["pairs"])
    pruned = res.get("/api/review/run1/pseudo?fit=1")
    assert pruned.status_code == 404 and f"newest {KEEP_SAMPLE_FITS}" in pruned.get_json()["error"]
    for bad in ("0", "x", "-1", "99999999999"):
        assert res.get(f"/api/review/run1/pseudo?fit={bad}").status_code == 400
    assert client_as("annotator").get("/api/review/run1/pseudo?fit=4").status_code == 403
    empty = res.get("/api/review/nobody/pseudo").get_json()
    assert empty["fit"] is None and empty["fits"] == [] and empty["pairs"] == []


def test_an_oracle_pair_is_rendered_on_a_researchers_request(client_as, add_pairs, engine, send):
    (pid,) = add_pairs(1)
    with Session(engine) as s:  # as the oracle teacher writes its pairs: never rendered, nobody's to label
        p = s.get(Pair, pid)
        p.render_status, p.labels_wanted, p.left_clip, p.right_clip = "imported", 0, None, None
        s.commit()
    res = client_as("researcher")
    assert res.get(f"/api/review/pairs/{pid}").get_json()["render_status"] == "imported"
    r = send(res, f"/api/review/pairs/{pid}/render")
    assert r.status_code == 202 and r.get_json() == {"pair_id": pid, "render_status": "pending"}
    assert res.get(f"/api/review/pairs/{pid}").get_json()["render_status"] == "pending"
    assert send(res, "/api/review/pairs/nope/render").status_code == 404
    assert send(res, f"/api/review/pairs/{pid}/render", csrf=False).status_code == 400
    (human,) = add_pairs(1, ready=False)
    with Session(engine) as s:
        s.get(Pair, human).render_status = "failed"
        s.commit()
    assert send(res, f"/api/review/pairs/{human}/render").status_code == 409
    assert send(client_as("annotator"), f"/api/review/pairs/{pid}/render").status_code == 403


@pytest.mark.parametrize("query", ["sort=nope", "order=up", "gold=maybe", "page=0", "per_page=500", "page=x"])
def test_bad_review_queries_are_400(client_as, add_pairs, query):
    add_pairs(1)
    assert client_as("researcher").get(f"/api/review/run1?{query}").status_code == 400


def test_pages_carry_their_scripts_and_unknown_pairs_are_404(client_as, add_pairs):
    add_pairs(1)
    res = client_as("researcher")
    assert b"review.js" in res.get("/research/review?run=run1").data
    assert b"pair.js" in res.get("/research/pairs/run1-p0001").data
    assert res.get("/api/review/pairs/nope").status_code == 404
    assert res.get("/api/review/nope").get_json()["total"] == 0
