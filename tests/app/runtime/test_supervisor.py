"""One learner per run (lease), crash recording, restarts and clean stops of the supervised processes."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import timedelta

import pytest
from sqlalchemy import select
from sqlmodel import Session

from app.bench.serve import wait_for
from app.runtime.learner_proc import EXIT_BUSY, checkpoint_dir, run_config
from app.runtime.supervisor import Supervisor
from app.store.engine import transact
from app.store.lease import LeaseHeld, acquire, release, renew
from app.store.models import LearnerLease, Run

TINY = [
    "seed_steps=50",
    "unsup_steps=100",
    "feedback_every=200",
    "queries_per_session=2",
    "budget=4",
    "segment_length=10",
    "sac.hidden_dim=16",
    "sac.batch_size=16",
    "reward_hidden_dim=16",
    "reward_updates=10",
    "reward_update_epochs=0",
    "checkpoint_every=100",
    "eval_pairs=16",
    "threads=1",
    "steps=100000",
]


def add_run(engine, run_id="r1", status="running", config=None, method="pebble"):
    with Session(engine) as s:
        s.add(
            Run(
                id=run_id,
                env="cartpole_swingup",
                method=method,
                teacher="human",
                status=status,
                budget=4,
                config_json=json.dumps(config if config is not None else {"set": TINY}),
            )
        )
        s.commit()
    return run_id


def lease_of(engine, run_id):
    with Session(engine) as s:
        return s.get(LearnerLease, run_id)


def run_of(engine, run_id):
    with Session(engine) as s:
        return s.get(Run, run_id)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_a_second_learner_for_a_run_is_refused_until_the_lease_expires(engine, clock):
    add_run(engine)
    transact(engine, acquire, "r1", "host:1", clock())
    with pytest.raises(LeaseHeld, match="already has a learner"):
        transact(engine, acquire, "r1", "host:2", clock())
    assert transact(engine, renew, "r1", "host:1", clock())
    clock.advance(16)  # no heartbeat: the holder is presumed dead
    lease = transact(engine, acquire, "r1", "host:2", clock())
    assert lease.holder == "host:2" and lease.pid == 2
    assert not transact(engine, renew, "r1", "host:1", clock())  # the old one learns it lost the run
    assert not transact(engine, release, "r1", "host:1")
    assert transact(engine, release, "r1", "host:2")
    transact(engine, acquire, "r1", "host:3", clock() + timedelta(seconds=1))


def test_learner_process_refuses_to_start_on_a_leased_run(app, engine, clock):
    from app.config import utcnow

    add_run(engine)
    transact(engine, acquire, "r1", "otherhost:1", utcnow())
    url = str(engine.url)
    proc = subprocess.run(
        [sys.executable, "-m", "app.runtime.learner_proc", "r1", "--db", url, "--instance", str(app.instance_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == EXIT_BUSY, proc.stderr
    assert "already has a learner" in proc.stderr
    assert lease_of(engine, "r1").holder == "otherhost:1"  # untouched


def test_run_config_reads_presets_sets_and_budget(engine):
    add_run(engine, config={"preset": "cpu", "set": ["unsup_steps=123"], "feedback_every": 77})
    cfg = run_config(run_of(engine, "r1"))
    assert (cfg.loop.env, cfg.loop.method, cfg.loop.unsup_steps) == ("cartpole_swingup", "pebble", 123)
    assert (cfg.loop.feedback_every, cfg.loop.budget) == (77, 4)
    assert cfg.loop.ask_early and cfg.loop.fit_in_background  # a human run: people should not wait
    assert cfg.loop.first_ask_step == cfg.loop.seed_steps == 1000  # first pairs from the random steps
    add_run(engine, "r2", config={"set": ["ask_early=false"]})
    assert not run_config(run_of(engine, "r2")).loop.ask_early  # the config has the last word


def test_a_crashing_learner_marks_its_run_failed_with_the_traceback(app, engine):
    add_run(engine, config={"set": ["no_such_field=1"]})
    sup = Supervisor(
        str(engine.url),
        app.instance_path,
        app.config["PREFLAB"].media_dir,
        render_workers=0,
        log=lambda m: None,
    )
    try:
        sup.tick()
        run = wait_for(lambda: (r := run_of(engine, "r1")).status == "failed" and r, timeout=120)
        assert "unknown config field 'no_such_field'" in run.error and "Traceback" in run.error
        wait_for(lambda: not sup.pids() or sup.tick() or not sup.pids(), timeout=30)
        sup.tick()
        assert "r1" not in sup.learners  # a failed run is not restarted
        assert lease_of(engine, "r1") is None
    finally:
        sup.stop()


@pytest.mark.slow
def test_supervisor_restarts_a_killed_learner_from_its_checkpoint_and_stops_cleanly(app, engine):
    add_run(engine)
    media = app.config["PREFLAB"].media_dir
    sup = Supervisor(
        str(engine.url), app.instance_path, media, render_workers=1, poll_s=0.3, log=lambda m: print(m)
    )
    sup.start()
    try:
        first = wait_for(lambda: (x := lease_of(engine, "r1")) and x.resumed_step is not None and x, 120)
        assert first.resumed_step == 0
        ckpts = checkpoint_dir(app.instance_path, "r1")
        wait_for(lambda: ckpts.is_dir() and len(list(ckpts.glob("ckpt-*"))) >= 2, 180)
        pids = sup.pids()
        assert set(pids) == {"r1", "render-0"}
        ours = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, pids["r1"]) == min(19, ours + sup.learner_nice)
        assert os.getpriority(os.PRIO_PROCESS, pids["render-0"]) == ours  # people wait on renders
        os.kill(pids["r1"], signal.SIGKILL)
        second = wait_for(
            lambda: (x := lease_of(engine, "r1")) and x.pid != first.pid and x.resumed_step is not None and x,
            120,
        )
        assert second.resumed_step >= 100  # resumed from a checkpoint, not from scratch
        assert run_of(engine, "r1").status == "running"
        # A researcher presses Stop: the learner checkpoints and exits; the render worker stays.
        with Session(engine) as s:
            r = s.get(Run, "r1")
            r.status = "stopped"
            s.add(r)
            s.commit()
        wait_for(lambda: "r1" not in sup.pids(), 120)
        assert lease_of(engine, "r1") is None
        children = list(sup.pids().values())
    finally:
        sup.stop()
    assert children and not any(alive(p) for p in children)
    assert not alive(pids["r1"])


def test_a_render_role_supervisor_starts_no_learner(app, engine):
    """Issue 13: ``--role render`` keeps render workers only; a running run's learner is another host's job."""
    add_run(engine)
    sup = Supervisor(str(engine.url), app.instance_path, app.config["PREFLAB"].media_dir, render_workers=1,
                     run_learners=False, log=lambda m: None)  # fmt: skip
    try:
        sup.tick()
        assert sup.learners == {} and len(sup.workers) == 1 and lease_of(engine, "r1") is None
    finally:
        sup.stop()


@pytest.mark.slow
def test_a_campaign_is_rendered_but_never_gets_a_learner(app, engine, tmp_path):
    """Issue 27: a running campaign's pairs are rendered by the supervisor's render worker, and no learner
    process runs for it, while the learner run beside it gets one."""
    from app.config import utcnow
    from app.store.campaign_import import import_campaign
    from app.store.campaigns import CampaignConfig, check_file
    from app.store.models import Pair
    from learner.pair_files import write_pair_file
    from learner.pair_make import MakeConfig, make_pairs

    path = tmp_path / "c.jsonl"
    write_pair_file(path, make_pairs(MakeConfig(env="cartpole_swingup", pairs=2, segment_length=6)))
    cfg = CampaignConfig(env="cartpole_swingup", run_id="camp", k=1, gold_first=0)
    import_campaign(engine, check_file(path, "cartpole_swingup"), cfg, utcnow())
    add_run(engine)  # r1: a learner run, running
    sup = Supervisor(str(engine.url), app.instance_path, app.config["PREFLAB"].media_dir, render_workers=1,
                     poll_s=0.3, log=lambda m: None)  # fmt: skip

    def rendered() -> bool:
        with Session(engine) as s:
            return set(s.exec(select(Pair.render_status).where(Pair.run_id == "camp")).scalars()) == {"ready"}

    sup.start()
    try:
        wait_for(rendered, 120)
        wait_for(lambda: "r1" in sup.pids(), 60)
        assert set(sup.pids()) == {"r1", "render-0"}  # a learner for the run, none for the campaign
        assert "camp" not in sup.learners and lease_of(engine, "camp") is None
    finally:
        sup.stop()
    assert not sup.learner_log("camp").exists()  # no learner process was ever started for it


def test_serve_role_web_runs_the_web_server_only(tmp_path):
    """``preflab serve --role web``: pages and the first researcher, no learner, no render worker, no run."""
    import requests

    from app.bench.serve import ServeProcess

    srv = ServeProcess(tmp_path / "instance", ["--role", "web"]).start()
    try:
        assert requests.get(srv.url + "/healthz", timeout=10).json() == {"ok": True}
        assert srv.password  # the first researcher is made by a web process
        time.sleep(2)
        web = srv.web_pid()
        assert web is not None and srv.children() == [web]  # the web process, nothing else spawned
        assert len(srv.children(of=web)) == 1  # gunicorn's master and its one worker
        assert any("role web" in line for line in srv.lines)
    finally:
        assert srv.stop() == 0
    con = sqlite3.connect(tmp_path / "instance" / "preflab.sqlite")
    assert con.execute("SELECT COUNT(*) FROM runs").fetchone() == (0,)
    con.close()


def test_serve_with_several_web_workers_shares_sessions_across_them(tmp_path):
    """``preflab serve --role web --workers 2``: gunicorn forks two web processes; a login made through
    one is honoured by whichever answers next (one secret, one database), and SIGTERM stops them all."""
    from app.bench.serve import Client, ServeProcess

    srv = ServeProcess(tmp_path / "instance", ["--role", "web", "--workers", "2"]).start()
    try:
        web = wait_for(srv.web_pid, timeout=30, what="the web process")
        workers = wait_for(lambda: len(srv.children(of=web)) == 2 and srv.children(of=web), timeout=60,
                           what="2 workers")  # fmt: skip
        import requests

        researcher = Client(srv.url).login("researcher", srv.password)
        cookies = researcher.http.cookies.get_dict()
        # A new connection each time, so either worker may accept it: the session holds on both.
        answered = [requests.get(srv.url + "/api/runs", cookies=cookies, timeout=10).status_code for _ in range(30)]
        assert answered == [200] * 30 and len(workers) == 2
    finally:
        assert srv.stop() == 0
    assert not srv.children() and not any(os.path.exists(f"/proc/{p}") for p in workers)


def test_kill9_of_serve_takes_its_web_process_along(tmp_path):
    """A kill -9 of ``preflab serve`` leaves no web process behind holding the port (PR_SET_PDEATHSIG on
    gunicorn's master, which then stops its worker)."""
    import requests

    from app.bench.serve import ServeProcess

    srv = ServeProcess(tmp_path / "instance", ["--role", "web"]).start()
    web = wait_for(srv.web_pid, timeout=30, what="the web process")
    (worker,) = wait_for(lambda: srv.children(of=web), timeout=30, what="its worker")
    assert requests.get(srv.url + "/healthz", timeout=10).status_code == 200
    os.kill(srv.proc.pid, signal.SIGKILL)
    srv.proc.wait()
    srv._reader.join(30)  # the pipe's last lines, then close it (stop() is not called)
    srv.proc.stdout.close()
    wait_for(lambda: not any(os.path.exists(f"/proc/{p}") for p in (web, worker)), timeout=60, what="web gone")
    with pytest.raises(requests.ConnectionError):
        requests.get(srv.url + "/healthz", timeout=5)


def test_serve_with_waitress_keeps_the_web_server_in_its_own_process(tmp_path):
    """``--server waitress`` (gunicorn's absence on Windows picks it too): the web server is a thread of
    serve, no process is spawned for it; more than one web process then is a usage error."""
    import requests

    from app.bench.serve import ServeProcess

    srv = ServeProcess(tmp_path / "instance", ["--role", "web", "--server", "waitress"]).start()
    try:
        assert requests.get(srv.url + "/healthz", timeout=10).json() == {"ok": True}
        time.sleep(1)
        assert srv.children() == []
    finally:
        assert srv.stop() == 0
    bad = subprocess.run([sys.executable, "-m", "app.runtime.serve", "--role", "web", "--server", "waitress",
                          "--workers", "2", "--port", "0"], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PREFLAB_INSTANCE": str(tmp_path / "other")})  # fmt: skip
    assert bad.returncode == 2 and "--workers > 1 needs --server gunicorn" in bad.stderr
