"""Labels are never lost or doubled: commit before 201 (kill -9), the k cap under a state machine
(RELIABILITY 12, 13, 14); agreement arithmetic."""

from __future__ import annotations

import http.cookiejar
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
import urllib.request
from datetime import timedelta

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test
from sqlalchemy import func, select
from sqlmodel import Session

from app.store import queries
from app.store.agreement import agreement
from app.store.engine import transact
from app.store.models import Label, Pair
from tests.app.conftest import account_id, shown_choice

SERVERS = {  # the two web servers preflab serve can run (app.runtime.prefork: gunicorn's master + 1 worker)
    "waitress": textwrap.dedent(
        """
        import sys
        from waitress import serve
        from app import create_app
        from app.config import Settings
        serve(create_app(Settings(instance_path=sys.argv[1], secret_key="k")), host="127.0.0.1",
              port=int(sys.argv[2]), threads=2)
        """
    ),
    "gunicorn": textwrap.dedent(
        """
        import sys
        from app import create_app
        from app.config import Settings
        from app.runtime.prefork import run_gunicorn
        run_gunicorn(lambda: create_app(Settings(instance_path=sys.argv[1], secret_key="k")), "127.0.0.1",
                     int(sys.argv[2]), 1, 2, lambda url: None)
        """
    ),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("server", sorted(SERVERS))
def test_label_committed_before_201_survives_kill9(app, add_pairs, make_user, settings, server):
    """RELIABILITY 13: kill -9 the server (every process of it) right after a 201; the row is in the file."""
    (pid,) = add_pairs(1)
    acct = make_user("ann")
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-c", SERVERS[server], str(settings.instance_path), str(port)],
                            start_new_session=True)  # fmt: skip
    try:
        base = f"http://127.0.0.1:{port}"
        opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))
        for _ in range(300):  # up to 30 s: gunicorn boots its worker first
            try:
                page = opener.open(base + "/login").read().decode()
                break
            except OSError:
                time.sleep(0.1)
        token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
        form = f"username=ann&password={acct.password}&csrf_token={token}".encode()
        opener.open(urllib.request.Request(base + "/login", data=form))
        page = opener.open(base + "/").read().decode()
        token = re.search(r'name="csrf-token" content="([^"]+)"', page).group(1)
        assert json.load(opener.open(base + "/api/pairs/next"))["pair_id"] == pid
        req = urllib.request.Request(
            base + f"/api/pairs/{pid}/label",
            data=b'{"choice": "right"}',
            method="POST",
            headers={"Content-Type": "application/json", "X-CSRFToken": token},
        )
        assert opener.open(req).status == 201
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # no shutdown hooks, no chance to flush anything late
        proc.wait()
    con = sqlite3.connect(app.extensions["preflab.engine"].url.database)
    stored = shown_choice("k", account_id(app, "ann"), pid, "right")  # "right" as pressed, in the learner's order
    assert con.execute("SELECT pair_id, choice FROM labels").fetchall() == [(pid, stored)]
    con.close()


def test_unique_constraint_backs_one_label_per_annotator(engine, add_pairs, make_user, clock):
    """RELIABILITY 12: even past the API checks, the database refuses a second row."""
    from sqlalchemy.exc import IntegrityError

    (pid,) = add_pairs(1, k=3)
    make_user("ann")
    with Session(engine) as s:
        s.add(Label(pair_id=pid, annotator_id=1, choice="left"))
        s.commit()
        s.add(Label(pair_id=pid, annotator_id=1, choice="right"))
        with pytest.raises(IntegrityError):
            s.commit()


def test_redundancy_cap_state_machine(engine, make_user, clock, add_pairs):
    """RELIABILITY 14: reserve / label / skip / undo / expire by 3 annotators on 3 pairs with k=2;
    invariant: labels per pair ≤ k and the pair's counter equals its label rows."""
    for name in ("a", "b", "c"):
        make_user(name)
    ids = add_pairs(3, k=2)
    start = clock.now

    class QueueMachine(RuleBasedStateMachine):
        def __init__(self):
            super().__init__()
            self.now = start
            self.held: dict[int, str] = {}
            with Session(engine) as s:
                s.exec(Label.__table__.delete())
                s.exec(Pair.__table__.update().values(labels_count=0, reserved_by=None, reserved_until=None))
                s.commit()

        @rule(who=st.integers(1, 3))
        def reserve(self, who):
            pair = transact(engine, queries.claim_next, who, self.now, 60)
            if pair is not None:
                self.held[who] = pair.id

        @rule(
            who=st.integers(1, 3),
            choice=st.sampled_from(["left", "right", "equal", "skip"]),
            pair=st.sampled_from(ids),
            own=st.booleans(),
        )
        def label(self, who, choice, pair, own):
            target = self.held.get(who, pair) if own else pair
            try:
                transact(engine, queries.submit_label, target, who, choice, self.now)
            except queries.QueueError as exc:
                assert exc.status == 409

        @rule(who=st.integers(1, 3), pair=st.sampled_from(ids))
        def undo(self, who, pair):
            try:
                transact(engine, queries.undo_label, pair, who, self.now, 20, 60)
            except queries.QueueError as exc:
                assert exc.status in (404, 409)

        @rule(seconds=st.sampled_from([1, 30, 61, 120]))
        def expire(self, seconds):
            self.now += timedelta(seconds=seconds)

        @invariant()
        def cap_holds(self):
            with Session(engine) as s:
                for p in s.exec(select(Pair)).scalars():
                    n = s.exec(
                        select(func.count()).select_from(Label).where(Label.pair_id == p.id)
                    ).scalar_one()
                    assert n == p.labels_count <= p.labels_wanted
                    reserved = p.reserved_by is not None and p.reserved_until >= self.now
                    if reserved:  # whoever holds it has not labeled it
                        mine = select(Label).where(Label.pair_id == p.id, Label.annotator_id == p.reserved_by)
                        assert s.exec(mine).first() is None

    run_state_machine_as_test(
        QueueMachine, settings=settings(max_examples=25, stateful_step_count=25, deadline=None)
    )


def test_agreement_arithmetic():
    rows = [
        ("p1", "ann", "human", "left"),
        ("p1", "bob", "human", "left"),
        ("p1", "cy", "human", "right"),
        ("p2", "ann", "human", "equal"),
        ("p2", "bob", "human", "equal"),
        ("p3", "ann", "human", "skip"),
        ("p3", "bob", "human", "left"),
        ("p1", "oracle", "oracle", "left"),
        ("p2", "oracle", "oracle", "right"),
    ]
    a = agreement(rows)
    assert a["pairs_with_several_labels"] == 2 and a["annotator_pairs"] == 4
    assert a["pairwise_agreement"] == pytest.approx(2 / 4)
    by = {r["annotator"]: r for r in a["annotators"]}
    assert by["ann"]["oracle_agreement"] == pytest.approx(0.5) and by["cy"]["oracle_agreement"] == 0.0
    assert by["cy"]["peer_agreement"] == 0.0 and by["bob"]["labels"] == 3
    # chance: 6 preference labels — left 3, right 1, equal 2
    p_e = (3 / 6) ** 2 + (1 / 6) ** 2 + (2 / 6) ** 2
    assert a["kappa"] == pytest.approx((0.5 - p_e) / (1 - p_e))
    assert agreement([])["pairwise_agreement"] is None
