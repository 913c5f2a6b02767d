"""How many SQL statements an answered pair costs on the common path (issue 28): a regression fails here.

Counted on the engine (every statement the driver executes, BEGINs included; COMMITs are not statements
the cursor runs). The common path: an ordinary ready pair claimed by ``next`` and answered in time.
"""

from __future__ import annotations

from sqlalchemy import event

from tests.app.conftest import engine_of

#: Per request: BEGIN IMMEDIATE, the account (the login guard, in the same transaction), then next's one
#: query and one UPDATE, or label's UPDATE and INSERT. The issue's aim: at most 8 per answered pair.
NEXT_STATEMENTS = 4
LABEL_STATEMENTS = 4


def _counted(app):
    seen: list[str] = []
    event.listen(engine_of(app), "before_cursor_execute", lambda _c, _cur, stmt, *_: seen.append(stmt))
    return seen


def test_an_answered_pair_costs_at_most_eight_statements(app, client_as, add_pairs, send, rows, clock):
    c = client_as()
    ids = add_pairs(6)
    c.get("/api/pairs/next")  # the first request warms what is loaded once (the page's own reads)
    send(c, f"/api/pairs/{ids[0]}/label", {"choice": "left"})
    seen = _counted(app)
    per_next, per_label = [], []
    for pid in ids[1:]:
        k = len(seen)
        body = c.get("/api/pairs/next").get_json()
        per_next.append(len(seen) - k)
        assert body["pair_id"] == pid  # the queue's order, one pair each time
        clock.advance(1)
        k = len(seen)
        assert send(c, f"/api/pairs/{pid}/label", {"choice": "right"}).status_code == 201
        per_label.append(len(seen) - k)
    in_requests = list(seen)
    assert rows() == 6
    assert max(per_next) <= NEXT_STATEMENTS, (per_next, seen[-12:])
    assert max(per_label) <= LABEL_STATEMENTS, (per_label, seen[-12:])
    begins = [x for x in in_requests if x.strip().upper().startswith("BEGIN")]
    assert len(begins) == 2 * len(ids[1:]) and set(begins) == {"BEGIN IMMEDIATE"}  # one transaction a request
    assert any(s.lstrip().upper().startswith("UPDATE PAIRS") and "RETURNING" in s.upper() for s in seen)


def test_refusals_still_say_why(app, client_as, add_pairs, send):
    """The one-statement answer falls back to the checks that tell a refusal apart, writing nothing."""
    c, other = client_as(), client_as()
    a, b = add_pairs(2)
    assert c.get("/api/pairs/next").get_json()["pair_id"] == a
    r = send(other, f"/api/pairs/{a}/label", {"choice": "left"})
    assert r.status_code == 409 and "not reserved for you" in r.get_json()["error"]
    assert send(c, "/api/pairs/nope/label", {"choice": "left"}).status_code == 404
    assert send(c, f"/api/pairs/{a}/label", {"choice": "left"}).status_code == 201
    r = send(c, f"/api/pairs/{a}/label", {"choice": "left"})
    assert r.status_code == 409 and "already labeled" in r.get_json()["error"]


def test_gold_draws_with_nothing_to_promote_cost_no_statement(app, client_as, add_pairs, send):
    """Every answer draws gold (rate 1) on a run none of whose pairs can become gold: after the first scan the
    draw costs nothing until the next scan is due (it used to cost two counts and two lookups each time)."""
    from sqlmodel import Session

    from app.store.models import Run

    c = client_as()
    ids = add_pairs(8)
    with Session(engine_of(app)) as s:
        run = s.get(Run, "run1")
        run.gold_rate, run.gold_margin = 1.0, 1e9  # every answer draws; no pair is clear enough to be gold
        s.add(run)
        s.commit()
    c.get("/api/pairs/next")  # the first draw scans (and finds nothing)
    send(c, f"/api/pairs/{ids[0]}/label", {"choice": "left"})
    seen = _counted(app)
    for pid in ids[1:]:  # the test clock stands still: no scan is due again
        k = len(seen)
        assert c.get("/api/pairs/next").get_json()["pair_id"] == pid
        assert len(seen) - k <= NEXT_STATEMENTS, seen[k:]
        assert send(c, f"/api/pairs/{pid}/label", {"choice": "right"}).status_code == 201


def test_the_hand_out_never_reads_the_payload(app, client_as, add_pairs, send):
    """What next reads back is the page's fields, not the segments' payload (kilobytes a pair)."""
    c = client_as()
    ids = add_pairs(3)
    seen = _counted(app)
    for pid in ids:
        assert c.get("/api/pairs/next").get_json()["pair_id"] == pid
        assert send(c, f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
    reads = [x for x in seen if "RETURNING" in x.upper() or x.lstrip().upper().startswith("SELECT")]
    assert reads and not [x for x in reads if "payload" in x.lower()], reads


def test_the_answer_insert_gives_every_column_of_a_label(app, client_as, add_pairs, send):
    """The answer's Core INSERT lists its columns by hand: a column added to Label must be added there too."""
    from app.store.models import Label

    c = client_as()
    (pid,) = add_pairs(1)
    seen = _counted(app)
    assert c.get("/api/pairs/next").get_json()["pair_id"] == pid
    assert send(c, f"/api/pairs/{pid}/label", {"choice": "left"}).status_code == 201
    (insert,) = [x for x in seen if x.lstrip().upper().startswith("INSERT INTO LABELS")]
    named = insert[insert.index("(") + 1 : insert.index(")")].replace(" ", "").split(",")
    assert sorted(named) == sorted(c.name for c in Label.__table__.c if c.name != "id")
