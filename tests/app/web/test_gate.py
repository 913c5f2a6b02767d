"""A gate that holds, hostile input, one deployment (issue 25; RELIABILITY 32, 34–40). Property 33 through
the real CLI is in tests/e2e/test_one_secret.py."""

from __future__ import annotations

import json
import os
import re
import stat
import tracemalloc
from dataclasses import replace

from sqlalchemy import select
from sqlmodel import Session

from app import create_app
from app.config import Settings
from app.store import db
from app.store.models import Label, Pair, Run
from app.store.users import create_user
from tests.app.conftest import account_id, engine_of, login, shown_choice
from tests.app.web.test_gold import CLEAR, _gold, _returns

SECRET = "test-secret"
URL_RE = re.compile(r"^/media/pair/[A-Za-z0-9_.:-]+/[ab][0-9a-f]{24}\.mp4$")


def _press(app, client, pair_id, learner_choice, expect=201):
    me = account_id(app, client.account.name)
    r = client.post(f"/api/pairs/{pair_id}/label", json={"choice": shown_choice(SECRET, me, pair_id, learner_choice)},
                    headers={"X-CSRFToken": client.csrf})  # fmt: skip
    assert r.status_code == expect, r.json
    return r


def _standing(client_as, name):
    rows = client_as("researcher").get("/api/agreement?run=run1").json["annotators"]
    return {r["annotator"]: r for r in rows}[name]


def test_32_the_undo_and_history_attack_teaches_nothing_and_gold_counts_once_settled(app, client_as, add_pairs,
                                                                                   clock):  # fmt: skip
    ids = add_pairs(6, gold_first=5)
    _returns(app, ids, CLEAR)
    with Session(engine_of(app)) as s:
        run = s.get(Run, "run1")
        run.gold_pass = 5
        s.add(run)
        s.commit()
    ann = client_as(name="blind")
    rounds = 0
    while (pair := ann.get("/api/pairs/next").json) is not None:
        rounds += 1
        truth = _gold(app)[pair["pair_id"]][1]
        wrong = {"left": "right", "right": "left"}[truth]
        _press(app, ann, pair["pair_id"], wrong)
        history = ann.get("/api/me/history").json
        # What the attack read: today's gold numbers, a reserved_until only gold answers had.
        assert set(history["today"]) == {"labels_today", "median_response_ms"}
        assert all(a["reserved_until"] is None for a in history["answers"])
        assert _standing(client_as, "blind")["qualification"] in ("qualifying", "pending")  # not judged yet
        undo = ann.post(f"/api/pairs/{pair['pair_id']}/undo", headers={"X-CSRFToken": ann.csrf})
        assert undo.status_code == 200
        _press(app, ann, pair["pair_id"], wrong)  # the blind answer stays what it was
        clock.advance(21)  # past the undo window: final, and only now counted
        assert ann.post(f"/api/pairs/{pair['pair_id']}/undo", headers={"X-CSRFToken": ann.csrf}).status_code == 409
    # 5 of 5 needed: the first settled wrong answer puts the mark out of reach, and nothing more comes.
    row = _standing(client_as, "blind")
    assert rounds == 1 and (row["qualification"], row["gold_answered"], row["gold_right"]) == ("failed", 1, 0)
    assert ann.get("/api/queue/why").json["reason"] == "not_qualified"


def test_32_a_gold_pair_reads_like_any_other(app, client_as, add_pairs, clock, send):
    ids = add_pairs(30, gold_first=1)
    _returns(app, ids, [(10.0, 1.0 + i / 10) for i in range(30)])
    researcher = client_as("researcher")
    r = send(researcher, "/api/runs/run1/labeling", {"gold_rate": 0.5, "gold_pass": 1}, method="put")
    assert r.status_code == 200
    ann = client_as()
    seen: dict[bool, list[dict]] = {True: [], False: []}
    for _ in range(14):
        before = ann.get("/api/me/progress").json
        pair = ann.get("/api/pairs/next").json
        served = ann.get("/api/me/progress").json
        gold = pair["pair_id"] in _gold(app)
        assert URL_RE.match(pair["left_url"]) and URL_RE.match(pair["right_url"])
        _press(app, ann, pair["pair_id"], _gold(app)[pair["pair_id"]][1] if gold else "left")
        after = ann.get("/api/me/progress").json
        entry = ann.get("/api/me/history?limit=1").json["answers"][0]
        seen[gold].append({
            "keys": tuple(sorted(pair)), "served_moves": served["queue_left"] - before["queue_left"],
            "answer_moves": after["queue_left"] - served["queue_left"],
            "done": after["done_total"] - before["done_total"],
            "reserved_s": (clock.now.fromisoformat(pair["reserved_until"].replace("Z", "+00:00")) - clock.now).seconds,
            "history_keys": tuple(sorted(entry)), "reserved_after": entry["reserved_until"],
            "response_ms": entry["response_ms"],
        })  # fmt: skip
        clock.advance(21)
    assert seen[True] and seen[False]  # both kinds were met
    for gold_row in seen[True]:
        assert gold_row == seen[False][0]  # every field an annotator can read: the same values


def test_32_gold_order_and_clip_names_are_each_annotators_own(app, client_as, add_pairs, clock):
    ids = add_pairs(6, gold_first=5)
    _returns(app, ids, CLEAR)
    people = [client_as(name=f"p{i}") for i in range(4)]
    orders, urls = [], []
    for c in people:
        pair = c.get("/api/pairs/next").json
        orders.append(pair["pair_id"])
        urls.append((pair["pair_id"], pair["left_url"], pair["right_url"]))
    assert len(set(orders)) > 1  # not everyone gets the same first gold pair
    first = urls[0]
    other = people[1]
    with other.get(first[1]) as r:
        assert r.status_code == 404  # another person's clip name is nothing to me
    with people[0].get(first[1]) as mine:
        assert mine.status_code == 200 and mine.mimetype == "video/mp4"
    assert other.get("/media/a.mp4").status_code == 404  # file names: researchers only
    # The same pair for two people: different names for the same clips.
    pid = first[0]
    all_urls = {u for p, left, right in urls if p == pid for u in (left, right)}
    assert len(all_urls) == 2 * sum(p == pid for p, _, _ in urls)


def test_32_an_answer_after_the_reservation_ran_out_is_refused_gold_or_not(app, client_as, add_pairs, clock, rows):
    ids = add_pairs(3, gold_first=1)
    _returns(app, ids, CLEAR[:3])
    ann = client_as()
    gold_pair = ann.get("/api/pairs/next").json
    assert gold_pair["pair_id"] in _gold(app)
    clock.advance(301)  # the lease is 300 s
    late = _press(app, ann, gold_pair["pair_id"], "left", expect=409)
    assert "ran out" in late.json["error"] and rows() == 0
    with Session(engine_of(app)) as s:  # an ordinary pair held past its lease answers the same
        s.get(Run, "run1").gold_first = 0
        s.commit()
    ordinary = ann.get("/api/pairs/next").json
    assert ordinary["pair_id"] not in _gold(app)
    clock.advance(301)
    assert _press(app, ann, ordinary["pair_id"], "left", expect=409).json["error"] == late.json["error"]
    assert rows() == 0


def test_34_an_excluded_account_cannot_undo_and_k_holds(app, client_as, add_pairs, send, rows):
    (pid,) = add_pairs(1, k=2)
    ann, other, researcher = client_as(name="ann"), client_as(name="other"), client_as("researcher")
    assert ann.get("/api/pairs/next").json["pair_id"] == pid
    _press(app, ann, pid, "left")
    assert send(researcher, "/api/annotators/ann/exclude").json["pairs_reopened"] == 1
    r = ann.post(f"/api/pairs/{pid}/undo", headers={"X-CSRFToken": ann.csrf})
    assert r.status_code == 403
    assert rows(Pair, Pair.id == pid, Pair.labels_count == 0, Pair.reserved_by.is_(None)) == 1
    assert ann.get("/api/me/history").json["answers"][0]["can_change"] is False
    for c in (other, client_as(name="third")):
        assert c.get("/api/pairs/next").json["pair_id"] == pid
        _press(app, c, pid, "right")
    valid = rows(Label, Label.pair_id == pid, Label.excluded.is_(False))
    assert valid == 2 and rows(Pair, Pair.id == pid, Pair.labels_count == 2) == 1  # k = 2, not 3


def test_35_password_change_goes_through_the_login_limit(app, client_as):
    me = client_as(name="pw")
    codes = []
    for _ in range(7):
        me.get("/account/password")
        form = {"current": "wrong-password", "new": "a-new-password", "confirm": "a-new-password",
                "csrf_token": me.csrf}  # fmt: skip
        codes.append(me.post("/account/password", data=form).status_code)
    assert codes[:5] == [400] * 5 and codes[5:] == [429, 429]
    form["current"] = me.account.password
    assert me.post("/account/password", data=form).status_code == 429  # even the right one, from here, for now


def test_35_a_printed_password_is_changed_at_first_login_and_only_the_admin_makes_researchers(app):
    from app.runtime.serve import ensure_researcher
    from tests.app.conftest import Account, csrf_of

    engine = engine_of(app)
    printed = db.transact(engine, ensure_researcher)
    c = app.test_client()
    assert login(c, Account("researcher", printed, "researcher")).headers["Location"] == "/research"
    assert c.get("/research").headers["Location"] == "/account/password"
    assert "one-time" in c.get("/account/password").get_data(as_text=True)
    token = csrf_of(c)
    assert c.get("/api/runs").status_code == 403
    made = c.post("/api/users", json={"name": "x", "role": "annotator"}, headers={"X-CSRFToken": token})
    assert made.status_code == 403
    new = "my-own-password-1"
    done = c.post("/account/password", data={"current": printed, "new": new, "confirm": new, "csrf_token": token})
    assert done.status_code == 200
    token = csrf_of(c)
    assert c.get("/api/runs").status_code == 200
    made = c.post("/api/users", json={"name": "res2", "role": "researcher"}, headers={"X-CSRFToken": token})
    assert made.status_code == 201
    second = app.test_client()
    assert login(second, Account("res2", made.json["password"], "researcher")).status_code == 302
    refused = second.post("/api/users", json={"name": "res3", "role": "researcher"},
                          headers={"X-CSRFToken": csrf_of(second)})  # fmt: skip
    assert refused.status_code == 403 and "admin" in refused.json["error"]
    assert second.post("/api/users", json={"name": "ann3", "role": "annotator"},
                       headers={"X-CSRFToken": csrf_of(second)}).status_code == 201  # fmt: skip


def _login_from(app, name, password, peer, forwarded=None):
    from tests.app.conftest import csrf_of

    c = app.test_client()
    c.environ_base["REMOTE_ADDR"] = peer
    headers = {"X-Forwarded-For": forwarded} if forwarded else {}
    c.get("/login", headers=headers)
    return c.post("/login", data={"username": name, "password": password, "csrf_token": csrf_of(c)}, headers=headers)


def test_36_a_flood_of_bad_logins_never_locks_the_owner_out(tmp_path, clock):
    proxy = "10.9.9.9"
    settings = Settings(instance_path=tmp_path / "i", secret_key="k", clock=clock, trusted_proxies=(f"{proxy}/32",))
    app = create_app(settings)
    pw = db.transact(engine_of(app), create_user, "ann", "annotator")
    # A guesser behind the proxy, at many addresses: far over the per-name limit (20 a minute).
    for i in range(30):
        r = _login_from(app, "ann", f"guess{i}", proxy, forwarded=f"203.0.113.{i}")
        assert r.status_code in (401, 429)
    assert r.status_code == 429  # the name is slowed down: a wrong password answers 429
    # The owner, through the same proxy, from their own address: in.
    assert _login_from(app, "ann", pw, proxy, forwarded="198.51.100.7").status_code == 302
    # Five bad tries from one client address block that address for the name, not the proxy's others.
    for _ in range(5):
        _login_from(app, "ann", "bad", proxy, forwarded="198.51.100.66")
    assert _login_from(app, "ann", pw, proxy, forwarded="198.51.100.66").status_code == 429
    assert _login_from(app, "ann", pw, proxy, forwarded="198.51.100.8").status_code == 302
    # X-Forwarded-For from anyone else is not believed: a peer cannot pick fresh addresses.
    for i in range(5):
        _login_from(app, "ann", "bad", "192.0.2.1", forwarded=f"198.18.0.{i}")
    assert _login_from(app, "ann", pw, "192.0.2.1", forwarded="198.18.0.99").status_code == 429
    engine_of(app).dispose()


def test_36_trusted_proxies_are_read_from_the_environment():
    assert Settings.from_env({"PREFLAB_TRUSTED_PROXIES": "127.0.0.1, 10.0.0.0/8"}).trusted_proxies == (
        "127.0.0.1/32", "10.0.0.0/8")
    import pytest

    with pytest.raises(ValueError, match="not an address"):
        Settings.from_env({"PREFLAB_TRUSTED_PROXIES": "proxy.example"})


def test_37_json_of_any_depth_answers_400(client_as, add_pairs, send):
    (pid,) = add_pairs(1)
    ann, researcher = client_as(), client_as("researcher")
    ann.get("/api/pairs/next")
    deep = "[" * 100_000  # 100 kB, under the request cap
    for client, url in ((ann, f"/api/pairs/{pid}/label"), (researcher, "/api/runs"), (researcher, "/api/users")):
        r = client.post(url, data=deep, content_type="application/json", headers={"X-CSRFToken": client.csrf})
        assert r.status_code == 400 and "nested" in r.json["error"], url
    choice = '{"choice": ' + "[" * 5000 + "]" * 5000 + "}"
    r = ann.post(f"/api/pairs/{pid}/label", data=choice, content_type="application/json",
                 headers={"X-CSRFToken": ann.csrf})  # fmt: skip
    assert r.status_code == 400
    config = {"env": "walker_walk", "method": "pebble", "config": {}}
    node = config["config"]
    for _ in range(400):
        node["x"] = {}
        node = node["x"]
    r = send(researcher, "/api/runs", config)
    assert r.status_code == 400 and "nested" in r.json["error"]


def _pair_line(pid: str, meta: dict) -> str:
    seg = {"observations": [[0.0] * 24] * 2, "actions": [[0.0] * 6] * 2}
    return json.dumps({"schema": "preflab.pair/1", "pair_id": pid, "run_id": "imp", "env": "walker_walk",
                       "segment_length": 2, "left": seg, "right": seg, "label": "left", "source": "oracle",
                       "annotator": "oracle", "created_at": "2026-12-12T10:00:00Z", "meta": meta})  # fmt: skip


def test_37_deep_meta_in_an_import_is_a_line_error(client_as, rows):
    researcher = client_as("researcher")
    meta: dict = {}
    node = meta
    for _ in range(400):
        node["m"] = {}
        node = node["m"]
    body = (_pair_line("ok-1", {"q": 1}) + "\n" + _pair_line("deep-1", meta) + "\n").encode()
    r = researcher.post("/import", data=body, headers={"X-CSRFToken": researcher.csrf})
    assert r.status_code == 400 and r.json["errors"][0]["line"] == 2 and "nested" in r.json["errors"][0]["message"]
    deep_json = _pair_line("deep-2", {}).replace('"meta": {}', '"meta": ' + "[" * 5000 + "]" * 5000)
    r = researcher.post("/import", data=deep_json.encode(), headers={"X-CSRFToken": researcher.csrf})
    assert r.status_code == 400 and r.json["errors"][0]["line"] == 1
    assert rows(Pair) == 0


def test_37_an_import_streams_within_a_small_multiple_of_the_file(app, tmp_path):
    from app.store.datasets import import_jsonl

    path = tmp_path / "big.jsonl"
    rng_row = [[round(0.001 * i, 3) for i in range(24)]] * 50
    seg = {"observations": rng_row, "actions": [r[:6] for r in rng_row], "true_rewards": [0.5] * 50}
    with open(path, "w") as f:
        for i in range(1500):
            f.write(json.dumps({"schema": "preflab.pair/1", "pair_id": f"b-{i}", "run_id": "big", "env": "walker_walk",
                                "segment_length": 50, "left": seg, "right": seg, "label": "left", "source": "oracle",
                                "annotator": "oracle", "created_at": "2026-12-12T10:00:00Z"}) + "\n")  # fmt: skip
    size = path.stat().st_size

    def lines():
        with open(path, "rb") as f:
            yield from f

    tracemalloc.start()
    result = import_jsonl(engine_of(app), lines)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert result.pairs_added == 1500
    assert peak < 3 * size, f"peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB file"


def test_38_running_runs_are_capped(app, client_as, send):
    app.config["PREFLAB"] = replace(app.config["PREFLAB"], max_running_runs=2)
    researcher = client_as("researcher")
    made = [send(researcher, "/api/runs", {"env": "cartpole_swingup", "method": "pebble"}).json["run_id"]
            for _ in range(3)]  # fmt: skip
    assert [send(researcher, f"/api/runs/{r}/start").status_code for r in made] == [200, 200, 409]
    refused = send(researcher, f"/api/runs/{made[2]}/start")
    assert "PREFLAB_MAX_RUNNING_RUNS" in refused.json["error"]
    assert send(researcher, f"/api/runs/{made[0]}/stop").status_code == 200
    assert send(researcher, f"/api/runs/{made[2]}/start").status_code == 200
    with Session(engine_of(app)) as s:
        assert len(s.exec(select(Run.id).where(Run.status == "running")).all()) == 2


def test_38_campaigns_run_no_learner_so_they_are_not_capped(app, client_as, send):
    app.config["PREFLAB"] = replace(app.config["PREFLAB"], max_running_runs=1)
    researcher = client_as("researcher")
    live = send(researcher, "/api/runs", {"env": "cartpole_swingup", "method": "pebble"}).json["run_id"]
    with Session(engine_of(app)) as s:
        s.add_all([Run(id=c, env="walker_walk", method="campaign", campaign=True) for c in ("camp1", "camp2")])
        s.commit()
    assert send(researcher, "/api/runs/camp1/start").status_code == 200
    assert send(researcher, f"/api/runs/{live}/start").status_code == 200  # the campaign took no learner's place
    assert send(researcher, "/api/runs/camp2/start").status_code == 200  # nor does it wait for one
    other = send(researcher, "/api/runs", {"env": "cartpole_swingup", "method": "pebble"}).json["run_id"]
    assert send(researcher, f"/api/runs/{other}/start").status_code == 409  # learner runs are still capped


def test_39_database_files_and_folders_are_private(tmp_path):
    app = create_app(Settings(instance_path=tmp_path / "inst", secret_key="k"))
    db.transact(engine_of(app), create_user, "ann", "annotator")  # a write: WAL and SHM exist now
    inst = tmp_path / "inst"
    files = [inst / "preflab.sqlite", inst / "preflab.sqlite-wal", inst / "preflab.sqlite-shm"]
    assert all(f.exists() for f in files)
    assert {oct(stat.S_IMODE(f.stat().st_mode)) for f in files} == {"0o600"}
    assert {oct(stat.S_IMODE(os.stat(d).st_mode)) for d in (inst, inst / "media")} == {"0o700"}
    engine_of(app).dispose()


def test_40_pages_with_a_csrf_token_are_private_no_store(app, client_as):
    ann, researcher = client_as(), client_as("researcher")
    for client, path in ((app.test_client(), "/login"), (ann, "/"), (ann, "/account/password"),
                         (researcher, "/research")):  # fmt: skip
        r = client.get(path)
        assert r.status_code == 200 and r.mimetype == "text/html"
        assert r.headers["Cache-Control"] == "private, no-store", path
    assert ann.get("/api/me/progress").headers["Cache-Control"] == "private, no-store"
