"""Second release's edges, each against the real app on a real SQLite file (RELIABILITY 23-28, 31)."""

from __future__ import annotations

import json
import time

import pytest
from sqlalchemy import select
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store.models import Label, LoginFailure, Run
from app.web.auth import safe_next


def _login(client, name: str, password: str, next_: str | None = None):
    client.get("/login")
    with client.session_transaction() as sess:
        token = sess.get("csrf", "")
    data = {"username": name, "password": password, "csrf_token": token}
    if next_ is not None:
        data["next"] = next_
    return client.post("/login", data=data)


BAD_NEXT = ["/\t/evil.com", "//evil.com", "https://evil.com/", "/\\evil.com", "/%09/evil.com", "/%5Cevil.com",
            "%2F%2Fevil.com", "javascript:alert(1)", "/\n/evil.com", "/%0d%0a/x", "evil.com", ""]  # fmt: skip


@pytest.mark.parametrize("target", BAD_NEXT)
def test_23_login_redirects_only_to_a_same_origin_path(app, make_user, target):
    acct = make_user("ann")
    r = _login(app.test_client(), acct.name, acct.password, target)
    assert r.status_code == 302 and r.headers["Location"] == "/"
    assert safe_next(target) is None


def test_23_a_local_next_survives_login(app, make_user):
    acct = make_user("rita", "researcher")
    c = app.test_client()
    r = c.get("/research?run=abc")
    assert r.status_code == 302 and "next=/research?run%3Dabc" in r.headers["Location"]
    assert _login(c, acct.name, acct.password, "/research?run=abc").headers["Location"] == "/research?run=abc"


def test_24_logout_ends_every_session_of_the_account(app, client_as):
    c = client_as("annotator", name="ann")
    saved = c.get_cookie("preflab_session").value
    other = app.test_client()  # the same account on a second device
    assert _login(other, "ann", c.account.password).status_code == 302
    assert c.post("/logout", data={"csrf_token": c.csrf}).status_code == 302
    replay = app.test_client()
    replay.set_cookie("preflab_session", saved)
    assert replay.get("/api/me/progress").status_code == 401  # a cookie saved before logout
    assert other.get("/api/me/progress").status_code == 401  # and the other device's session
    assert _login(replay, "ann", c.account.password).status_code == 302
    assert replay.get("/api/me/progress").status_code == 200  # a fresh login works


def test_25_an_api_call_without_a_session_is_401_not_a_csrf_error(app, add_pairs, rows):
    (pid,) = add_pairs(1)
    r = app.test_client().post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers={"X-CSRFToken": "x"})
    assert r.status_code == 401 and r.get_json()["error"] == "login required"
    assert rows() == 0


def test_26_login_limit_is_per_address_and_name_and_per_name_in_the_database(tmp_path, clock):
    settings = Settings(instance_path=tmp_path / "i", secret_key="k", clock=clock, login_attempts=3,
                        login_attempts_per_name=5)  # fmt: skip
    a, b = create_app(settings), create_app(settings)  # two web processes on one database
    from app.store import db
    from app.store.users import create_user

    pw = db.transact(a.extensions["preflab.engine"], create_user, "ann", "annotator")
    db.transact(a.extensions["preflab.engine"], create_user, "bob", "annotator")

    def attempt(app, name, password, ip):
        c = app.test_client()
        c.environ_base["REMOTE_ADDR"] = ip
        return _login(c, name, password)

    for i in range(3):  # spread over the two processes: one count
        assert attempt((a, b)[i % 2], "ann", "bad", "10.0.0.1").status_code == 401
    blocked = attempt(b, "ann", pw, "10.0.0.1")
    assert blocked.status_code == 429 and b"Too many bad logins" in blocked.data and blocked.mimetype == "text/html"
    assert attempt(a, "bob", "bad", "10.0.0.1").status_code == 401  # another name from that address: own count
    assert attempt(a, "ann", pw, "10.0.0.2").status_code == 302  # ann from elsewhere: 3 < 5 for the name
    for ip in ("10.0.0.3", "10.0.0.4"):
        assert attempt(a, "ann", "bad", ip).status_code == 401
    # 5 bad for the name from any address: a wrong password now answers 429, the right one still passes (36)
    assert attempt(b, "ann", "bad", "10.0.0.9").status_code == 429
    assert attempt(b, "ann", pw, "10.0.0.9").status_code == 302
    clock.advance(61)
    assert attempt(b, "ann", pw, "10.0.0.1").status_code == 302
    with Session(a.extensions["preflab.engine"]) as s:
        attempt(a, "zed", "bad", "10.0.0.1")  # a new failure purges the expired ones
        assert {f.key for f in s.exec(select(LoginFailure)).scalars()} == {"10.0.0.1|zed", "|zed"}
    for x in (a, b):
        x.extensions["preflab.engine"].dispose()


def test_26_an_unknown_name_costs_a_password_check(app, make_user):
    acct = make_user("ann")

    def seconds(name):
        c = app.test_client()
        best = 1e9
        for i in range(5):
            c.environ_base["REMOTE_ADDR"] = f"10.1.{len(name)}.{i}"
            t0 = time.perf_counter()
            assert _login(c, name, "wrong-password").status_code == 401
            best = min(best, time.perf_counter() - t0)
        return best

    known, unknown = seconds(acct.name), seconds("nobody-here")
    # Both pay one scrypt check (tens of ms); before, an unknown name answered in a few ms.
    assert unknown > 0.3 * known, (known, unknown)


@pytest.mark.parametrize(("url", "body", "method"), [
    ("/api/pairs/{pid}/label", {"choice": "left", "response_ms": 10**20}, "post"),
    ("/api/pairs/{pid}/label", {"choice": "left", "response_ms": -5}, "post"),
    ("/api/runs", {"env": "walker_walk", "method": "pebble", "budget": 10**30}, "post"),
    ("/api/runs", {"env": "walker_walk", "method": "pebble", "budget": -1}, "post"),
    ("/api/runs", {"env": "walker_walk", "method": "pebble", "budget": True}, "post"),
    ("/api/runs", {"env": "moon_walk", "method": "pebble"}, "post"),
    ("/api/runs", {"env": "walker_walk", "method": "magic"}, "post"),
    ("/api/runs/run1/teacher", {"teacher": "mixed", "audit_fraction": 1e300}, "put"),
    ("/api/runs/run1/teacher", {"teacher": "mixed", "audit_fraction": 2}, "put"),
])  # fmt: skip
def test_27_numbers_and_names_out_of_range_are_400(client_as, add_pairs, rows, url, body, method):
    (pid,) = add_pairs(1)
    c = client_as("researcher")
    c.get("/api/pairs/next")
    r = getattr(c, method)(url.format(pid=pid), json=body, headers={"X-CSRFToken": c.csrf})
    assert r.status_code == 400 and r.get_json()["error"]
    assert rows() == 0 and rows(Run) == 1 and rows(Run, Run.teacher != "human") == 0


@pytest.mark.parametrize("raw", [b'{"env": "walker_walk", "method": "pebble", "budget": NaN}',
                                 b'{"env": "walker_walk", "method": "pebble", "config": {"x": Infinity}}'])
def test_27_json_with_nan_or_infinity_is_refused(client_as, rows, raw):
    c = client_as("researcher")
    r = c.post("/api/runs", data=raw, content_type="application/json", headers={"X-CSRFToken": c.csrf})
    assert r.status_code == 400 and "not allowed" in r.get_json()["error"]
    assert rows(Run) == 0


def test_27_query_numbers_out_of_range_are_400(client_as):
    c = client_as("researcher")
    assert c.get("/api/runs/run1/metrics?after=" + "9" * 30).status_code == 400
    assert c.get("/api/runs/run1/metrics?after=x").status_code == 400
    assert c.get("/api/runs/run1/metrics?after=0").status_code == 200


def test_28_only_the_holder_of_the_reservation_may_answer(client_as, add_pairs, rows, clock, engine):
    a, b = client_as("annotator", name="ann"), client_as("annotator", name="bob")
    p1, p2 = add_pairs(2)
    handed = a.get("/api/pairs/next").get_json()["pair_id"]
    other = p2 if handed == p1 else p1
    def answer(c, pid):
        return c.post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers={"X-CSRFToken": c.csrf})

    # bob answers ann's pair; ann answers a ready pair nobody handed her: both refused, nothing stored
    assert answer(b, handed).status_code == 409 and answer(a, other).status_code == 409
    assert rows() == 0
    clock.advance(7.5)
    r = a.post(f"/api/pairs/{handed}/label", json={"choice": "left", "response_ms": 9_999_999},
               headers={"X-CSRFToken": a.csrf})  # fmt: skip
    assert r.status_code == 201
    with Session(engine) as s:
        (label,) = s.exec(select(Label)).scalars()
    assert label.response_ms == 7500  # the server's measure, not the page's claim


def test_31_clips_are_private_to_the_browser(client_as, add_pairs, app):
    add_pairs(1)
    c = client_as()
    url = c.get("/api/pairs/next").get_json()["left_url"]
    r = c.get(url)
    assert r.status_code == 200
    cc = r.headers["Cache-Control"]
    assert "private" in cc and "public" not in cc and "max-age=3600" in cc
    r.close()
    assert "Strict-Transport-Security" not in r.headers


def test_31_hsts_when_configured(tmp_path):
    app = create_app(Settings(instance_path=tmp_path, secret_key="k", secure_cookies=True, hsts_seconds=31536000))
    r = app.test_client().get("/healthz")
    assert r.headers["Strict-Transport-Security"] == "max-age=31536000"
    app.extensions["preflab.engine"].dispose()


def test_an_annotator_opening_the_dashboard_gets_an_html_403_page(client_as):
    c = client_as("annotator")
    page = c.get("/research", headers={"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"})  # a browser
    assert page.status_code == 403 and page.mimetype == "text/html"
    assert b"403" in page.data and b"researchers only" in page.data and b"Back to labeling" in page.data
    script = c.get("/research", headers={"Accept": "application/json"})
    assert script.status_code == 403 and script.get_json() == {"error": "researchers only"}


def test_29_sides_are_shown_in_random_order_and_mapped_back_once(client_as, add_pairs, engine, app):
    from app.store.datasets import export_lines
    from app.store.queries import SWAP_CHOICE
    from tests.app.conftest import account_id

    n = 40
    ids = add_pairs(n)
    c = client_as("annotator", name="ann")
    with Session(engine) as s:
        from app.store.models import Pair

        clips = {p.id: (p.left_clip, p.right_clip) for p in s.exec(select(Pair)).scalars()}
    media = app.config["PREFLAB"].media_dir
    pressed, shown = {}, {}
    for i in range(n):
        body = c.get("/api/pairs/next").get_json()
        pid = body["pair_id"]
        # URLs name nothing (RELIABILITY 32): which clip is on the left is read off the bytes served there
        with c.get(body["left_url"]) as clip:
            shown[pid] = clip.data != (media / clips[pid][0]).read_bytes()
        pressed[pid] = ("left", "right", "equal")[i % 3]
        assert c.post(f"/api/pairs/{pid}/label", json={"choice": pressed[pid]},
                      headers={"X-CSRFToken": c.csrf}).get_json()["choice"] == pressed[pid]  # fmt: skip
    assert set(shown) == set(ids) and 10 <= sum(shown.values()) <= 30  # both orders, near half each
    with Session(engine) as s:
        labels = {lab.pair_id: lab for lab in s.exec(select(Label)).scalars()}
        lines = [json.loads(x) for x in export_lines(s, "run1")]
    for pid, lab in labels.items():
        assert lab.swapped is shown[pid]
        assert lab.choice == (SWAP_CHOICE[pressed[pid]] if shown[pid] else pressed[pid])  # the learner's order
    assert {x["swapped"] for x in lines} == {True, False} and all(
        x["label"] == labels[x["pair_id"]].choice for x in lines)
    # the draw is the same at every ask (undo hands the same order back) and per annotator
    ann = account_id(app, "ann")
    from app.store.queries import shown_swapped

    assert all(shown_swapped("test-secret", ann, pid) is shown[pid] for pid in ids)
    assert [shown_swapped("test-secret", ann + 1, pid) for pid in ids] != [shown[pid] for pid in ids]
    stats = client_as("researcher").get("/api/agreement?run=run1").get_json()
    (mine,) = [r for r in stats["annotators"] if r["annotator"] == "ann"]
    sided = [pid for pid in ids if pressed[pid] != "equal"]
    assert mine["left_rate"] == pytest.approx(sum(pressed[p] == "left" for p in sided) / len(sided))
    assert mine["skip_rate"] == 0.0 and mine["median_response_ms"] is not None


def test_29_a_swapped_answer_reaches_the_learner_in_its_order(client_as, add_pairs, engine, clock):
    from app.runtime.human_teacher import SQLTeacher
    from tests.app.conftest import account_id

    ids = add_pairs(12)
    c = client_as("annotator", name="ann")
    ann = account_id(c.application, "ann")
    from app.store.queries import shown_swapped

    for _ in ids:
        pid = c.get("/api/pairs/next").get_json()["pair_id"]
        c.post(f"/api/pairs/{pid}/label", json={"choice": "left"}, headers={"X-CSRFToken": c.csrf})
    clock.advance(60)
    teacher = SQLTeacher(engine, "run1", "walker_walk", 8, clock=clock, undo_window_s=20)
    got = dict(teacher.poll())
    assert set(got) == set(ids)
    assert {pid: got[pid] for pid in ids} == {pid: 0.0 if shown_swapped("test-secret", ann, pid) else 1.0
                                              for pid in ids}  # fmt: skip


def test_24_a_password_change_ends_every_other_session(app, client_as, auth_helpers):
    login, csrf_of = auth_helpers
    me = client_as(name="pw")
    other = app.test_client()
    assert login(other, me.account).status_code == 302  # the same account in a second browser
    page = me.get("/account/password")
    assert page.status_code == 200 and b"Change your password" in page.data
    form = {"csrf_token": me.csrf, "current": "wrong", "new": "a-new-secret-1", "confirm": "a-new-secret-1"}
    assert me.post("/account/password", data=form).status_code == 400  # the current password first
    form["current"] = me.account.password
    assert me.post("/account/password", data={**form, "confirm": "other"}).status_code == 400
    assert me.post("/account/password", data={**form, "new": "short", "confirm": "short"}).status_code == 400
    assert other.get("/api/me/progress").status_code == 200  # nothing changed so far
    done = me.post("/account/password", data=form)
    assert done.status_code == 200 and b"Password changed" in done.data
    assert other.get("/api/me/progress").status_code == 401  # the other session ended
    assert me.get("/api/me/progress").status_code == 200  # this one goes on, on the new version
    fresh = app.test_client()
    from tests.app.conftest import Account

    assert login(fresh, Account("pw", me.account.password, "annotator")).status_code == 401
    assert login(fresh, Account("pw", "a-new-secret-1", "annotator")).status_code == 302
