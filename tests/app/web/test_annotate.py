"""The labeling API: claim, answer, repeat, reservations, undo, progress (RELIABILITY 3, 11, 12, 13)."""

from __future__ import annotations

from app.store.models import Label, Pair


def test_page_renders_for_annotator(client_as):
    c = client_as("annotator")
    r = c.get("/")
    assert r.status_code == 200
    assert b'name="csrf-token"' in r.data and b"label.js" in r.data


def test_next_pair_contract_and_204_when_empty(client_as, add_pairs):
    c = client_as("annotator")
    assert c.get("/api/pairs/next").status_code == 204
    (pid,) = add_pairs(1)
    r = c.get("/api/pairs/next")
    assert r.status_code == 200
    body = r.get_json()
    assert {"pair_id", "left_url", "right_url", "segment_length", "fps"} <= set(body)
    assert body["pair_id"] == pid and body["left_url"].startswith(f"/media/pair/{pid}/a") and body["fps"] == 30
    assert "true_rewards" not in r.get_data(as_text=True)  # humans never see rewards


def test_pending_pairs_are_not_served(client_as, add_pairs):
    add_pairs(2, ready=False)
    assert client_as().get("/api/pairs/next").status_code == 204


def test_label_201_then_repeat_409(client_as, add_pairs, send, rows, clock):
    c = client_as()
    (pid,) = add_pairs(1)
    c.get("/api/pairs/next")
    clock.advance(2.5)
    r = send(c, f"/api/pairs/{pid}/label", {"choice": "left"})
    assert r.status_code == 201
    assert rows() == 1
    again = send(c, f"/api/pairs/{pid}/label", {"choice": "right"})
    assert again.status_code == 409 and "error" in again.get_json()
    assert rows() == 1 and rows(Label, Label.choice == "left") == 1


def test_response_time_is_stored(client_as, add_pairs, send, engine, clock):
    from sqlmodel import Session

    c = client_as()
    (a, b) = add_pairs(2)
    c.get("/api/pairs/next")
    clock.advance(3.0)
    send(c, f"/api/pairs/{a}/label", {"choice": "equal"})
    c.get("/api/pairs/next")
    clock.advance(4.0)
    send(c, f"/api/pairs/{b}/label", {"choice": "skip", "response_ms": 1500})  # page's own measure, smaller
    with Session(engine) as s:
        assert (
            s.get(Pair, a)
            and s.exec(Label.__table__.select().where(Label.pair_id == a)).first().response_ms == 3000
        )
        assert s.exec(Label.__table__.select().where(Label.pair_id == b)).first().response_ms == 1500


def test_bad_input_writes_nothing(client_as, add_pairs, send, rows, app):
    c = client_as()
    (pid,) = add_pairs(1)
    c.get("/api/pairs/next")
    assert send(c, f"/api/pairs/{pid}/label", {"choice": "up"}).status_code == 400
    assert send(c, f"/api/pairs/{pid}/label", {"choice": 3}).status_code == 400
    assert send(c, f"/api/pairs/{pid}/label", {"choice": "left", "response_ms": "x"}).status_code == 400
    assert (
        c.post(
            f"/api/pairs/{pid}/label",
            data="[]",
            content_type="application/json",
            headers={"X-CSRFToken": c.csrf},
        ).status_code
        == 400
    )
    assert send(c, "/api/pairs/nope/label", {"choice": "left"}).status_code == 404
    assert send(c, f"/api/pairs/{pid}/label", {"choice": "left"}, csrf=False).status_code == 400
    big = {"choice": "left", "pad": "x" * (app.config["PREFLAB"].max_request_bytes + 10)}
    assert send(c, f"/api/pairs/{pid}/label", big).status_code == 413
    assert rows() == 0


def test_someone_elses_reserved_pair_409(client_as, add_pairs, send, rows):
    a, b = client_as(name="ann"), client_as(name="bob")
    (pid,) = add_pairs(1)
    assert a.get("/api/pairs/next").get_json()["pair_id"] == pid
    assert b.get("/api/pairs/next").status_code == 204  # A holds the only pair
    r = send(b, f"/api/pairs/{pid}/label", {"choice": "left"})
    assert r.status_code == 409 and "reserved" in r.get_json()["error"]
    assert rows() == 0


def test_reservation_expires_and_reload_returns_mine(client_as, add_pairs, clock, send, rows, app):
    a, b = client_as(name="ann"), client_as(name="bob")
    p1, p2 = add_pairs(2)
    assert a.get("/api/pairs/next").get_json()["pair_id"] == p1
    assert a.get("/api/pairs/next").get_json()["pair_id"] == p1  # a reload gives back my reservation
    assert a.get(f"/api/pairs/next?exclude={p1}").get_json()["pair_id"] == p2  # preloading the next one
    assert b.get("/api/pairs/next").status_code == 204
    clock.advance(app.config["PREFLAB"].lease_seconds + 1)
    assert b.get("/api/pairs/next").get_json()["pair_id"] == p1  # expired: reclaimed
    assert send(a, f"/api/pairs/{p1}/label", {"choice": "left"}).status_code == 409
    assert send(b, f"/api/pairs/{p1}/label", {"choice": "left"}).status_code == 201
    assert rows() == 1


def test_redundancy_k_distinct_annotators(client_as, add_pairs, send, rows):
    cs = [client_as(name=f"a{i}") for i in range(3)]
    (pid,) = add_pairs(1, k=2)
    for c in cs[:2]:
        assert c.get("/api/pairs/next").get_json()["pair_id"] == pid
        assert send(c, f"/api/pairs/{pid}/label", {"choice": "right"}).status_code == 201
        assert c.get("/api/pairs/next").status_code == 204  # never the same pair twice for me
    assert cs[2].get("/api/pairs/next").status_code == 204  # k reached
    assert send(cs[2], f"/api/pairs/{pid}/label", {"choice": "right"}).status_code == 409
    assert rows() == 2


def test_undo_within_window(client_as, add_pairs, send, rows, clock, app):
    c = client_as()
    p1, p2 = add_pairs(2)
    c.get("/api/pairs/next")
    assert send(c, f"/api/pairs/{p1}/label", {"choice": "left"}).status_code == 201
    r = send(c, f"/api/pairs/{p1}/undo")
    assert r.status_code == 200 and r.get_json()["pair_id"] == p1
    assert rows() == 0
    assert c.get("/api/pairs/next").get_json()["pair_id"] == p1  # mine again
    assert send(c, f"/api/pairs/{p1}/label", {"choice": "right"}).status_code == 201
    clock.advance(app.config["PREFLAB"].undo_seconds + 1)
    assert send(c, f"/api/pairs/{p1}/undo").status_code == 409
    assert send(c, f"/api/pairs/{p2}/undo").status_code == 404
    assert rows(Label, Label.choice == "right") == 1


def test_progress_counts_today_and_queue(client_as, add_pairs, send, clock):
    c = client_as()
    ids = add_pairs(3)
    assert c.get("/api/me/progress").get_json() == {"done_today": 0, "done_total": 0, "queue_left": 3}
    c.get("/api/pairs/next")
    send(c, f"/api/pairs/{ids[0]}/label", {"choice": "left"})
    assert c.get("/api/me/progress").get_json() == {"done_today": 1, "done_total": 1, "queue_left": 2}
    clock.advance(24 * 3600)
    assert c.get("/api/me/progress").get_json()["done_today"] == 0


def test_my_history_shows_what_i_pressed_as_shown_and_what_i_may_change(client_as, add_pairs, clock):
    ids = add_pairs(3)
    c = client_as(name="ann")
    pressed = {}
    for choice in ("left", "right", "skip"):
        body = c.get("/api/pairs/next").get_json()
        clock.advance(4)
        pressed[body["pair_id"]] = (choice, body["left_url"])
        assert c.post(f"/api/pairs/{body['pair_id']}/label", json={"choice": choice},
                      headers={"X-CSRFToken": c.csrf}).status_code == 201  # fmt: skip
        clock.advance(8)
    h = c.get("/api/me/history").get_json()
    assert [a["pair_id"] for a in h["answers"]] == list(reversed(list(pressed)))  # newest first
    for a in h["answers"]:
        choice, left_url = pressed[a["pair_id"]]
        assert a["choice"] == choice and a["left_url"] == left_url  # as it was shown to me
        assert a["response_ms"] == 4000
    assert [a["can_change"] for a in h["answers"]] == [True, True, False]  # undo window 20 s
    assert h["today"] == {"labels_today": 3, "median_response_ms": 4000}  # no gold numbers (RELIABILITY 32)
    assert set(pressed) == set(ids)
    oldest = h["answers"][-1]["pair_id"]
    assert c.post(f"/api/pairs/{oldest}/undo", headers={"X-CSRFToken": c.csrf}).status_code == 409  # too late
    assert c.get("/api/me/history?limit=0").status_code == 400


def test_progress_counts_the_queue_up_to_a_cap(client_as, add_pairs, monkeypatch):
    from app.store import progress

    monkeypatch.setattr(progress, "QUEUE_LEFT_CAP", 3)  # the real cap is 1,000 pairs
    add_pairs(5)
    c = client_as()
    assert c.get("/api/me/progress").get_json() == {"done_today": 0, "done_total": 0, "queue_left": 3,
                                                    "queue_left_more": True}  # fmt: skip
    monkeypatch.setattr(progress, "QUEUE_LEFT_CAP", 5)
    assert c.get("/api/me/progress").get_json()["queue_left"] == 5 and "queue_left_more" not in \
        c.get("/api/me/progress").get_json()


def test_a_stopped_run_serves_nothing_and_counts_nothing(client_as, add_pairs, app):
    """Issue 29: a stopped run's pairs are not handed out (its learner is not there), nor counted as left."""
    from sqlmodel import Session

    from app.store.models import Run
    from tests.app.conftest import engine_of

    add_pairs(2, run_id="old")
    (live,) = add_pairs(1, run_id="live")
    with Session(engine_of(app)) as s:
        s.get(Run, "old").status = "stopped"
        s.commit()
    c = client_as()
    assert c.get("/api/me/progress").json["queue_left"] == 1
    assert c.get("/api/pairs/next").json["pair_id"] == live
    c.post(f"/api/pairs/{live}/label", json={"choice": "left"}, headers={"X-CSRFToken": c.csrf})
    assert c.get("/api/pairs/next").status_code == 204 and c.get("/api/me/progress").json["queue_left"] == 0


def test_leaving_the_page_gives_my_pairs_back_at_once(client_as, add_pairs, rows):
    """Issue 29: the page's pagehide beacon (a form post with the CSRF token) releases what I held."""
    ids = add_pairs(2)
    ann, other = client_as(name="leaver"), client_as(name="stayer")
    held = {ann.get("/api/pairs/next").json["pair_id"], ann.get(f"/api/pairs/next?exclude={ids[0]}").json["pair_id"]}
    assert held == set(ids) and other.get("/api/pairs/next").status_code == 204
    assert ann.post("/api/pairs/release", data={"csrf_token": "wrong"}).status_code == 400
    r = ann.post("/api/pairs/release", data={"csrf_token": ann.csrf})
    assert r.status_code == 200 and r.json == {"released": 2}
    assert rows(Pair, Pair.reserved_by.is_not(None)) == 0
    assert other.get("/api/pairs/next").json["pair_id"] in ids


def test_undo_hands_the_pair_back_with_its_task(client_as, add_pairs):
    (pid,) = add_pairs(1)
    c = client_as()
    first = c.get("/api/pairs/next").json
    c.post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers={"X-CSRFToken": c.csrf})
    again = c.post(f"/api/pairs/{pid}/undo", headers={"X-CSRFToken": c.csrf}).json
    assert (again["env"], again["instruction"], again["watch_first"]) == (first["env"], first["instruction"], True)
    assert again["left_url"] == first["left_url"]  # the same names, the same sides
