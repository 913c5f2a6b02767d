"""The data and account commands: user add, export, import, migrate (CLI contract)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from sqlmodel import Session, select
from werkzeug.security import check_password_hash

from app.cli.data import export_cmd, import_cmd, migrate_cmd, user_group
from app.store.engine import make_engine
from app.store.models import Annotator, Label


@pytest.fixture
def url(tmp_path):
    return f"sqlite:///{tmp_path / 'cli.sqlite'}"


def test_user_add_prints_password_last(url):
    r = CliRunner().invoke(user_group, ["add", "ann", "--role", "researcher", "--db", url])
    assert r.exit_code == 0, r.output
    password = r.stdout.strip().splitlines()[-1]
    engine = make_engine(url)
    with Session(engine) as s:
        user = s.exec(select(Annotator).where(Annotator.name == "ann")).one()
    assert user.role == "researcher" and check_password_hash(user.password_hash, password)
    again = CliRunner().invoke(user_group, ["add", "ann", "--role", "annotator", "--db", url])
    assert again.exit_code == 1 and "already exists" in again.stderr and len(again.stderr.splitlines()) == 1
    bad = CliRunner().invoke(user_group, ["add", "x", "--role", "king", "--db", url])
    assert bad.exit_code != 0
    engine.dispose()


def test_help_everywhere():
    for cmd, args in (
        (user_group, ["add", "--help"]),
        (export_cmd, ["--help"]),
        (import_cmd, ["--help"]),
        (migrate_cmd, ["--help"]),
    ):
        assert CliRunner().invoke(cmd, args).exit_code == 0


def test_export_import_round_trip(app, add_pairs, client_as, send, tmp_path, engine):
    ids = add_pairs(2)
    c = client_as(name="ann")
    for pid in ids:
        c.get("/api/pairs/next")
        send(c, f"/api/pairs/{pid}/label", {"choice": "right"})
    src = str(engine.url)
    out = tmp_path / "x.jsonl"
    r = CliRunner().invoke(export_cmd, ["--db", src, "--out", str(out), "--source", "human", "--run", "run1"])
    assert r.exit_code == 0 and "wrote 2" in r.stdout
    target = f"sqlite:///{tmp_path / 'copy.sqlite'}"
    r = CliRunner().invoke(import_cmd, [str(out), "--db", target])
    assert r.exit_code == 0 and "added 2 pairs and 2 labels" in r.stdout
    r = CliRunner().invoke(import_cmd, [str(out), "--db", target])
    assert "added 0 pairs and 0 labels" in r.stdout
    out2 = tmp_path / "y.jsonl"
    CliRunner().invoke(export_cmd, ["--db", target, "--out", str(out2)])
    assert out2.read_bytes() == out.read_bytes()


def test_import_bad_file_exit_code_and_one_line(tmp_path, url):
    f = tmp_path / "bad.jsonl"
    f.write_text('{"schema": "preflab.pair/1"}\nnot json\n')
    r = CliRunner().invoke(import_cmd, [str(f), "--db", url])
    assert r.exit_code == 1
    assert len(r.stderr.strip().splitlines()) == 1 and "line 1" in r.stderr and "line 2" in r.stderr
    engine = make_engine(url)
    with Session(engine) as s:
        assert s.exec(select(Label)).first() is None
    engine.dispose()


def test_migrate_command(url):
    r = CliRunner().invoke(migrate_cmd, ["--db", url])
    assert r.exit_code == 0 and "table labels" in r.stdout
    assert CliRunner().invoke(migrate_cmd, ["--db", url]).stdout.strip() == "schema is up to date"


def test_export_is_valid_jsonl(app, add_pairs, client_as, send, tmp_path, engine):
    (pid,) = add_pairs(1)
    c = client_as()
    c.get("/api/pairs/next")
    send(c, f"/api/pairs/{pid}/label", {"choice": "skip"})
    out = tmp_path / "z.jsonl"
    CliRunner().invoke(export_cmd, ["--db", str(engine.url), "--out", str(out)])
    (line,) = out.read_text().splitlines()
    assert json.loads(line)["label"] == "skip"
