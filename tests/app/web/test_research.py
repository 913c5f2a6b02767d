"""The researcher area: runs, teacher switch, metrics, pseudo-labels, agreement, accounts, HTTP data."""

from __future__ import annotations

import dataclasses
import io
import json

from sqlmodel import Session

from app.store.models import Annotator, Label, Metric, Pair, PseudoLabel, PseudoLabelRound, Run
from tests.app.conftest import account_id, shown_choice


def test_dashboard_page(client_as):
    r = client_as("researcher").get("/research")
    assert r.status_code == 200 and b"research.js" in r.data and b"<canvas" in r.data


def test_runs_contract(client_as, add_pairs):
    add_pairs(1)
    (run,) = client_as("researcher").get("/api/runs").get_json()
    want = {"run_id", "env", "method", "teacher", "status", "env_steps", "labels_used", "budget"}
    assert want <= set(run) and run["run_id"] == "run1" and run["status"] == "running"


def test_create_start_stop(client_as, send, rows):
    c = client_as("researcher")
    r = send(c, "/api/runs", {"env": "cheetah_run", "method": "strapper", "teacher": "mixed", "budget": 200})
    assert r.status_code == 201
    rid = r.get_json()["run_id"]
    assert r.get_json()["status"] == "created"
    assert send(c, f"/api/runs/{rid}/start").get_json()["status"] == "running"
    assert send(c, f"/api/runs/{rid}/start").status_code == 409  # already running
    assert send(c, f"/api/runs/{rid}/stop").get_json()["status"] == "stopped"
    assert send(c, f"/api/runs/{rid}/stop").status_code == 409
    assert send(c, "/api/runs/nope/start").status_code == 404
    assert send(c, f"/api/runs/{rid}/explode").status_code == 404
    assert send(c, "/api/runs", {"env": "", "method": "x"}).status_code == 400
    assert send(c, "/api/runs", {"env": "a", "method": "x", "teacher": "robot"}).status_code == 400
    assert send(c, "/api/runs", {"env": "a", "method": "x", "budget": -1}).status_code == 400
    assert rows(Run) == 1


def test_switch_teacher(client_as, send, add_pairs, rows):
    add_pairs(1)
    c = client_as("researcher")
    r = send(c, "/api/runs/run1/teacher", {"teacher": "mixed", "audit_fraction": 0.25}, method="put")
    assert (
        r.status_code == 200 and r.get_json()["teacher"] == "mixed" and r.get_json()["audit_fraction"] == 0.25
    )
    assert send(c, "/api/runs/run1/teacher", {"teacher": "robot"}, method="put").status_code == 400
    assert (
        send(
            c, "/api/runs/run1/teacher", {"teacher": "oracle", "audit_fraction": 2}, method="put"
        ).status_code
        == 400
    )
    assert send(c, "/api/runs/nope/teacher", {"teacher": "oracle"}, method="put").status_code == 404
    assert rows(Run, Run.teacher == "mixed") == 1


def test_metrics_and_pseudo_rounds(client_as, add_pairs, engine):
    add_pairs(1)
    with Session(engine) as s:
        for i in range(3):
            s.add(
                Metric(
                    run_id="run1",
                    env_step=1000 * i,
                    labels_used=10 * i,
                    episode_return=float(i),
                    reward_accuracy=0.5 + 0.1 * i,
                )
            )
        s.add(
            PseudoLabelRound(
                run_id="run1",
                round=1,
                n_candidates=100,
                n_passed=40,
                threshold=0.9,
                histogram={"edges": [0.5, 0.75, 1.0], "counts": [60, 40]},
                accuracy=0.925,
                env_step=6000,
                labels_used=10,
            )
        )
        s.commit()
    c = client_as("researcher")
    pts = c.get("/api/runs/run1/metrics").get_json()
    assert [p["env_step"] for p in pts] == [0, 1000, 2000]
    assert c.get(f"/api/runs/run1/metrics?after={pts[1]['id']}").get_json()[0]["env_step"] == 2000
    (rnd,) = c.get("/api/runs/run1/pseudo").get_json()
    assert rnd["n_passed"] == 40 and rnd["histogram"]["counts"] == [60, 40]
    assert rnd["accuracy"] == 0.925 and rnd["env_step"] == 6000 and rnd["labels_used"] == 10


def test_agreement_endpoint(client_as, add_pairs, send, engine):
    (pid,) = add_pairs(1, k=2)
    a, b = client_as(name="ann"), client_as(name="bob")
    for c, name in ((a, "ann"), (b, "bob")):  # both answer "left" in the learner's order
        c.get("/api/pairs/next")
        pressed = shown_choice("test-secret", account_id(c.application, name), pid, "left")
        assert send(c, f"/api/pairs/{pid}/label", {"choice": pressed}).status_code == 201
    with Session(engine) as s:
        s.add(Label(pair_id=pid, source="oracle", oracle_spec="scripted", choice="right"))
        s.commit()
    body = client_as("researcher").get("/api/agreement?run=run1").get_json()
    assert body["pairwise_agreement"] == 1.0 and body["pairs_with_several_labels"] == 1
    assert {r["annotator"]: r["oracle_agreement"] for r in body["annotators"]} == {"ann": 0.0, "bob": 0.0}


def test_add_user(client_as, send, rows):
    c = client_as("researcher")
    r = send(c, "/api/users", {"name": "newbie", "role": "annotator"})
    assert r.status_code == 201 and len(r.get_json()["password"]) >= 12
    assert send(c, "/api/users", {"name": "newbie"}).status_code == 409
    assert send(c, "/api/users", {"name": "bad name!"}).status_code == 400
    assert send(c, "/api/users", {"name": "x", "role": "king"}).status_code == 400
    assert rows(Annotator, Annotator.name == "newbie") == 1


def _label_some(client_as, add_pairs, send, n=2):
    ids = add_pairs(n)
    c = client_as(name="ann")
    for pid in ids:
        c.get("/api/pairs/next")
        assert send(c, f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
    return ids


def test_export_http_filters_and_no_pseudo(client_as, add_pairs, send, engine):
    """RELIABILITY 15: pseudo-labels live apart; exporting labels never includes them."""
    ids = _label_some(client_as, add_pairs, send)
    with Session(engine) as s:
        s.add(Label(pair_id=ids[0], source="oracle", oracle_spec="scripted(beta=inf)", choice="right"))
        rnd = PseudoLabelRound(
            run_id="run1", round=1, n_candidates=1, n_passed=1, threshold=0.9, histogram={}
        )
        s.add(rnd)
        s.flush()
        s.add(PseudoLabel(round_id=rnd.id, segment_ref="0:50", prob_left=0.99, passed=True))
        s.commit()
    c = client_as("researcher")
    every = [json.loads(x) for x in c.get("/export.jsonl").get_data(as_text=True).splitlines()]
    assert len(every) == 3 and {r["source"] for r in every} == {"human", "oracle"}
    human = [json.loads(x) for x in c.get("/export.jsonl?source=human").get_data(as_text=True).splitlines()]
    assert len(human) == 2 and all(r["source"] == "human" and r["annotator"] == "ann" for r in human)
    assert c.get("/export.jsonl?run=other").get_data() == b""
    assert c.get("/export.jsonl?source=pseudo").status_code == 400


def test_import_http_ok_bad_and_too_big(client_as, add_pairs, send, rows, app):
    _label_some(client_as, add_pairs, send)
    c = client_as("researcher")
    text = c.get("/export.jsonl").get_data()
    fresh = text.replace(b"run1-p", b"imp-p")
    r = c.post("/import", data=fresh, headers={"X-CSRFToken": c.csrf}, content_type="application/x-ndjson")
    assert r.status_code == 201 and r.get_json() == {"pairs_added": 2, "labels_added": 2, "lines": 2}
    assert c.post("/import", data=fresh, headers={"X-CSRFToken": c.csrf}).get_json()["labels_added"] == 0
    before = (rows(Pair), rows())
    broken = fresh.replace(b"imp-p", b"bad-p").replace(b'"label":"left"', b'"label":"up"', 1)
    r = c.post("/import", data=broken, headers={"X-CSRFToken": c.csrf})
    assert r.status_code == 400 and r.get_json()["errors"][0]["line"] == 1
    assert c.post("/import", data=broken, headers={}).status_code == 400  # no CSRF
    app.config["PREFLAB"] = dataclasses.replace(app.config["PREFLAB"], max_import_bytes=100)
    r = c.post("/import", data=fresh.replace(b"imp-p", b"big-p"), headers={"X-CSRFToken": c.csrf})
    assert r.status_code == 413 and r.headers["X-Frame-Options"] == "DENY"
    assert (rows(Pair), rows()) == before


def test_import_upload_form(client_as, add_pairs, send, rows):
    _label_some(client_as, add_pairs, send, n=1)
    c = client_as("researcher")
    text = c.get("/export.jsonl").get_data().replace(b"run1-p", b"up-p")
    r = c.post("/import", data={"file": (io.BytesIO(text), "x.jsonl")}, headers={"X-CSRFToken": c.csrf})
    assert r.status_code == 201 and r.get_json()["pairs_added"] == 1


def test_each_run_tells_annotators_what_better_means(client_as, add_pairs, send):
    add_pairs(2)
    ann, rita = client_as(name="ann"), client_as("researcher", name="rita")
    first = ann.get("/api/pairs/next").get_json()
    assert first["env"] == "walker_walk"
    assert first["instruction"] == "The better clip walks forward faster while staying upright."
    r = send(rita, "/api/runs/run1/labeling", {"instruction": "  Prefer the clip that falls less.  "}, method="put")
    assert r.status_code == 200 and r.get_json()["instruction"] == "Prefer the clip that falls less."
    assert ann.get("/api/pairs/next").get_json()["instruction"] == "Prefer the clip that falls less."
    assert send(rita, "/api/runs/run1/labeling", {"instruction": "x" * 501}, method="put").status_code == 400
    assert send(rita, "/api/runs/nope/labeling", {"instruction": "x"}, method="put").status_code == 404
    assert send(ann, "/api/runs/run1/labeling", {"instruction": "mine"}, method="put").status_code == 403
    back = send(rita, "/api/runs/run1/labeling", {"instruction": ""}, method="put").get_json()
    assert back["instruction"].startswith("The better clip walks")  # empty: the env's default again
    assert ann.get("/api/pairs/next").get_json()["watch_first"] is True
    off = send(rita, "/api/runs/run1/labeling", {"watch_first": False}, method="put").get_json()
    assert off["watch_first"] is False and off["instruction"].startswith("The better clip walks")  # kept
    assert ann.get("/api/pairs/next").get_json()["watch_first"] is False
    assert send(rita, "/api/runs/run1/labeling", {"watch_first": "no"}, method="put").status_code == 400
    made = send(rita, "/api/runs", {"env": "button-press", "method": "pebble", "instruction": "Press it."})
    assert made.status_code == 201 and made.get_json()["instruction"] == "Press it."
