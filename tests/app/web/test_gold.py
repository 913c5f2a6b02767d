"""Gold pairs, qualification and exclusion (issue 12, data quality item 3; RELIABILITY 30)."""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import select, update
from sqlmodel import Session

from app.store.models import Label, Pair, Run
from tests.app.conftest import account_id, engine_of, shown_choice

SECRET = "test-secret"


def _returns(app, ids, returns):
    """Give pairs known true returns (what the learner writes into ``meta``)."""
    with Session(engine_of(app)) as s:
        for pid, (left, right) in zip(ids, returns, strict=True):
            pair = s.get(Pair, pid)
            pair.meta = {**pair.meta, "return_left": left, "return_right": right}
            s.add(pair)
        s.commit()


def _gold(app):
    """{gold pair id: (original id, answer)}"""
    with Session(engine_of(app)) as s:
        rows = s.exec(select(Pair.id, Pair.gold_of, Pair.gold_answer).where(Pair.gold_answer.is_not(None))).all()
    return {pid: (orig, ans) for pid, orig, ans in rows}


def _answer(app, client, pair_id, learner_choice):
    me = account_id(app, client.account.name)
    r = client.post(f"/api/pairs/{pair_id}/label", json={"choice": shown_choice(SECRET, me, pair_id, learner_choice)},
                    headers={"X-CSRFToken": client.csrf})  # fmt: skip
    assert r.status_code == 201, r.json
    return r


def _next(client):
    r = client.get("/api/pairs/next")
    return r.json if r.status_code == 200 else None


CLEAR = [(10.0, 1.0), (1.0, 10.0), (9.0, 0.5), (0.2, 8.0), (7.0, 0.1), (0.0, 6.0)]
TOSS_UPS = [(5.0, 5.1), (4.0, 4.2)]


def test_new_annotators_see_gold_first_and_count_only_once_they_pass(app, client_as, add_pairs, rows, clock):
    ids = add_pairs(8, gold_first=5)
    _returns(app, ids, CLEAR + TOSS_UPS)
    good, bad = client_as(name="good"), client_as(name="bad")
    seen = []
    for i in range(5):
        pair = _next(good)
        gold = _gold(app)
        assert pair["pair_id"] in gold, f"pair {i} should be a gold pair"
        original, truth = gold[pair["pair_id"]]
        assert pair["pair_id"] != original and not pair["pair_id"].startswith("gold")  # ids give nothing away
        seen.append(original)
        _answer(app, good, pair["pair_id"], truth if i else {"left": "right", "right": "left"}[truth])  # 4 of 5
    # The five clearest relative margins were copied (ties by id: the second 10-vs-1 pair lost), no toss-up.
    assert {o for o, _ in _gold(app).values()} == {ids[0], *ids[2:6]}
    # Judged once the answers can no longer change (RELIABILITY 32): until then, nothing of the run.
    assert good.get("/api/pairs/next").status_code == 204
    assert good.get("/api/queue/why").json["reason"] == "checking"
    clock.advance(21)
    # Passed: now ordinary pairs, never one whose gold copy I answered.
    pair = _next(good)
    assert pair["pair_id"] not in _gold(app) and pair["pair_id"] not in seen
    _answer(app, good, pair["pair_id"], "left")
    assert rows(Pair, Pair.id == pair["pair_id"], Pair.labels_count == 1) == 1
    # Two wrong of the first two: 4 of 5 is out of reach, so nothing more for "bad", and the page says why.
    for _ in range(2):
        p = _next(bad)
        _answer(app, bad, p["pair_id"], {"left": "right", "right": "left"}[_gold(app)[p["pair_id"]][1]])
    clock.advance(21)
    assert bad.get("/api/pairs/next").status_code == 204
    why = bad.get("/api/queue/why").json
    assert why["reason"] == "not_qualified" and "0 of 2" in why["message"]
    # The dashboard's table: gold accuracy and standing per annotator.
    table = {r["annotator"]: r for r in client_as("researcher").get("/api/agreement?run=run1").json["annotators"]}
    assert (table["good"]["gold_accuracy"], table["good"]["qualification"]) == (0.8, "passed")
    assert (table["bad"]["gold_accuracy"], table["bad"]["qualification"]) == (0.0, "failed")
    # "Labels" is every answer, as the person's "Today" and the export count them (5 checks + 1; 2 checks);
    # agreement is over ordinary pairs only
    assert table["good"]["labels"] == 6 and table["bad"]["labels"] == 2
    assert table["bad"]["peer_agreement"] is None  # a full row, nulls where none


def test_a_run_with_too_few_judgeable_pairs_holds_nobody_to_checks(app, client_as, add_pairs, clock):
    """Issue 29: qualification stays off until the run has gold_first gold pairs a person could judge."""
    ids = add_pairs(2, gold_first=5)
    _returns(app, ids, TOSS_UPS)
    ann = client_as()
    pair = _next(ann)
    assert pair["pair_id"] in ids and not _gold(app)  # no pair is clear enough to be gold: no deadlock
    table = {r["annotator"]: r for r in client_as("researcher").get("/api/agreement?run=run1").json["annotators"]}
    assert table[ann.account.name]["qualification"] == "off"  # fewer gold pairs than gold_first: no gate
    _answer(app, ann, pair["pair_id"], "left")
    clear = add_pairs(1)
    _returns(app, clear, CLEAR[:1])
    assert _next(ann)["pair_id"] in ids and not _gold(app)  # looked 0 s ago: no rescan on every claim
    clock.advance(11)
    second = client_as()
    got = _next(second)["pair_id"]
    assert len(_gold(app)) == 1 and got not in _gold(app)  # 11 s later the clear pair is gold; 1 < 5: no gate
    table = {r["annotator"]: r for r in client_as("researcher").get("/api/agreement?run=run1").json["annotators"]}
    assert table[second.account.name]["qualification"] == "off"


def test_automatic_gold_skips_pairs_nobody_could_judge(app, add_pairs):
    """Issue 29: a clear reward gap between two degenerate clips (a walker fallen in both) is no check pair."""
    from app.store.gold import ensure_gold

    ids = add_pairs(3, gold_first=2)  # 8 steps a segment: the better clip must earn ≥ 0.8 (0.1 a step)
    _returns(app, ids, [(0.5, 0.05), (0.02, 0.6), (6.0, 1.0)])  # margins 0.82 / 0.94 / 0.71, all "clear"
    with Session(engine_of(app)) as s:
        assert ensure_gold(s, s.get(Run, "run1"), 3, datetime(2026, 12, 12, 10, tzinfo=timezone.utc)) == 1
        s.commit()
    assert {orig for orig, _ in _gold(app).values()} == {ids[2]}


def test_a_failed_annotator_sees_each_check_and_can_be_let_in(app, client_as, add_pairs, clock, send):
    ids = add_pairs(7, gold_first=5)
    _returns(app, ids, CLEAR + [(10.0, 1.0)])
    ann, researcher = client_as(name="miss"), client_as("researcher")
    for _ in range(2):  # two wrong of five: 4 needed, out of reach once settled
        p = _next(ann)
        _answer(app, ann, p["pair_id"], {"left": "right", "right": "left"}[_gold(app)[p["pair_id"]][1]])
    clock.advance(21)
    why = ann.get("/api/queue/why").json
    assert why["reason"] == "not_qualified" and len(why["checks"]) == 2
    for check in why["checks"]:
        assert check["you"] != check["expected"] and check["expected"] in ("left", "right")
        assert check["left_url"].startswith(f"/media/pair/{check['pair_id']}/")
    me = account_id(app, "miss")
    for check in why["checks"]:  # "expected" is the gold answer as it was shown to me
        assert shown_choice(SECRET, me, check["pair_id"], _gold(app)[check["pair_id"]][1]) == check["expected"]
    assert send(ann, "/api/runs/run1/let-in/miss").status_code == 403  # researchers only
    assert send(researcher, "/api/runs/run1/let-in/nobody").status_code == 404
    assert send(researcher, "/api/runs/run1/let-in/miss").json["qualification"] == "passed"
    got = _next(ann)
    assert got is not None and got["pair_id"] not in _gold(app)


def test_a_retest_gives_fresh_checks_and_only_they_decide(app, client_as, add_pairs, clock, send):
    """Issue 29: a person who failed is re-tested on check pairs they have not seen; passing those lets them in,
    and their first answers no longer count against them (a retest also takes back a let-in)."""
    ids = add_pairs(14, gold_first=2)
    _returns(app, ids, [(10.0, 1.0 + i / 10) for i in range(14)])  # all clear: new gold can be made
    ann, researcher = client_as(name="miss"), client_as("researcher")
    first = []
    for _ in range(2):  # both wrong: failed (needs 2 of 2)
        p = _next(ann)
        first.append(p["pair_id"])
        _answer(app, ann, p["pair_id"], {"left": "right", "right": "left"}[_gold(app)[p["pair_id"]][1]])
    clock.advance(21)
    assert ann.get("/api/queue/why").json["reason"] == "not_qualified"
    assert send(ann, "/api/runs/run1/retest/miss").status_code == 403  # researchers only
    assert send(researcher, "/api/runs/run1/retest/nobody").status_code == 404
    assert send(researcher, "/api/runs/run1/let-in/miss").json["qualification"] == "passed"
    r = send(researcher, "/api/runs/run1/retest/miss").json  # the let-in is taken back: checks decide again
    assert r["qualification"] == "qualifying" and r["fresh_checks"] >= 2
    for _ in range(2):  # fresh check pairs, never the ones answered before; answered right this time
        p = _next(ann)
        assert p["pair_id"] in _gold(app) and p["pair_id"] not in first
        _answer(app, ann, p["pair_id"], _gold(app)[p["pair_id"]][1])
    clock.advance(21)
    got = _next(ann)
    assert got is not None, ann.get("/api/queue/why").json
    assert got["pair_id"] not in _gold(app)  # passed: ordinary pairs now
    table = {x["annotator"]: x for x in researcher.get("/api/agreement?run=run1").json["annotators"]}
    assert table["miss"]["qualification"] == "passed" and table["miss"]["gold_answered"] == 4  # all still shown


def test_gold_keeps_coming_at_the_run_rate(app, client_as, add_pairs, send, clock):
    ids = add_pairs(40, gold_first=1)
    _returns(app, ids, [(10.0, 1.0 + i / 10) for i in range(40)])  # all clear: gold can grow on demand
    researcher = client_as("researcher")
    r = send(researcher, "/api/runs/run1/labeling", {"gold_rate": 0.5, "gold_pass": 1}, method="put")
    assert r.status_code == 200 and r.json["gold_rate"] == 0.5
    ann = client_as()
    kinds, originals = [], []
    for _ in range(24):
        pair = _next(ann)
        gold = _gold(app)
        kinds.append(pair["pair_id"] in gold)
        originals.append(gold[pair["pair_id"]][0] if kinds[-1] else pair["pair_id"])
        _answer(app, ann, pair["pair_id"], gold[pair["pair_id"]][1] if kinds[-1] else "left")
        # new gold is looked for at most every 10 s (gold.SCAN_EVERY_S); a gold answer counts once its
        # 20 s undo window has closed (RELIABILITY 32)
        clock.advance(21)
    assert kinds[0]  # the qualification pair
    assert 6 <= sum(kinds[1:]) <= 17  # about half of the 23 after it (a keyed draw, fixed by the secret)
    assert len(set(originals)) == 24  # never the same segments twice, as gold or not
    with Session(engine_of(app)) as s:
        assert s.get(Run, "run1").gold_rate == 0.5


def test_researcher_marks_gold_and_gold_settings_are_checked(app, client_as, add_pairs, send):
    ids = add_pairs(2, gold_first=1)
    _returns(app, ids, TOSS_UPS)
    researcher, ann = client_as("researcher"), client_as()
    assert send(ann, "/api/runs/run1/gold", {"pair_id": ids[0], "answer": "left"}).status_code == 403
    assert send(researcher, "/api/runs/run1/gold", {"pair_id": ids[0], "answer": "up"}).status_code == 400
    assert send(researcher, "/api/runs/run1/gold", {"pair_id": "nope", "answer": "left"}).status_code == 404
    r = send(researcher, "/api/runs/run1/gold", {"pair_id": ids[0], "answer": "right"})
    assert r.status_code == 201 and _gold(app) == {r.json["gold_pair_id"]: (ids[0], "right")}
    assert _next(ann)["pair_id"] == r.json["gold_pair_id"]
    for body in ({"gold_first": 10**9}, {"gold_rate": 0.9}, {"gold_first": 2, "gold_pass": 3}, {"gold_first": 1.5},
                 {"gold_margin": True}):  # fmt: skip
        resp = send(researcher, "/api/runs/run1/labeling", body, method="put")
        assert resp.status_code == 400, body
    with Session(engine_of(app)) as s:
        run = s.get(Run, "run1")
        assert (run.gold_first, run.gold_pass, run.gold_rate) == (1, 1, 0.05)  # nothing changed
    off = send(researcher, "/api/runs/run1/labeling", {"gold_first": 0}, method="put")
    assert off.status_code == 200 and (off.json["gold_first"], off.json["gold_pass"]) == (0, 0)  # pass follows


def test_30_an_excluded_annotator_is_flagged_reopened_and_stopped(app, client_as, add_pairs, send, rows):
    ids = add_pairs(3)
    ann, other, researcher = client_as(name="ann"), client_as(name="other"), client_as("researcher")
    for _ in range(2):
        _answer(app, ann, _next(ann)["pair_id"], "left")
    r = send(researcher, "/api/annotators/ann/exclude")
    assert r.json == {"name": "ann", "excluded": True, "labels_flagged": 2, "pairs_reopened": 2}
    assert rows(Label, Label.excluded.is_(True)) == 2 and rows(Pair, Pair.labels_count == 0) == 3
    assert ann.get("/api/pairs/next").status_code == 204
    assert ann.get("/api/queue/why").json["reason"] == "excluded"
    left = ids[2]
    refused = ann.post(f"/api/pairs/{left}/label", json={"choice": "left"}, headers={"X-CSRFToken": ann.csrf})
    assert refused.status_code == 403
    # The reopened pairs go to someone else; the export keeps the excluded answers, flagged.
    got = {_answer(app, other, (p := _next(other))["pair_id"], "right") and p["pair_id"] for _ in range(3)}
    assert got == set(ids)
    lines = [line for line in researcher.get("/export.jsonl").get_data(as_text=True).splitlines() if line]
    import json

    flagged = [json.loads(x) for x in lines if json.loads(x).get("excluded")]
    assert len(lines) == 5 and {x["annotator"] for x in flagged} == {"ann"} and len(flagged) == 2
    # Including again lets them label new pairs; old answers stay excluded (nothing counts twice).
    assert send(researcher, "/api/annotators/ann/include").json["excluded"] is False
    assert rows(Label, Label.excluded.is_(True)) == 2
    assert send(researcher, "/api/annotators/nobody/exclude").status_code == 404
    with Session(engine_of(app)) as s:  # annotators cannot exclude anyone
        s.exec(update(Run).values(status="running"))
        s.commit()
    assert send(ann, "/api/annotators/other/exclude").status_code == 403


def test_turning_qualification_off_takes_the_pass_mark_with_it(client_as, add_pairs, send):
    """Issue 29: "qualify on the first 0" with the form's pass mark still 4 is accepted (it was refused)."""
    add_pairs(1, gold_first=5)
    researcher = client_as("researcher")
    r = send(researcher, "/api/runs/run1/labeling", {"gold_first": 0, "gold_pass": 4}, method="put")
    assert r.status_code == 200 and (r.json["gold_first"], r.json["gold_pass"]) == (0, 0)
    bad = send(researcher, "/api/runs/run1/labeling", {"gold_first": 3, "gold_pass": 4}, method="put")
    assert bad.status_code == 400 and "at most 3" in bad.json["error"]
