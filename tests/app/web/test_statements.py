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
