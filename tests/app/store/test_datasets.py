"""JSONL export/import (RELIABILITY 18, 19): validation, all-or-nothing, idempotence, round trip."""

from __future__ import annotations

import json
from datetime import timedelta
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlmodel import Session

from app.store import datasets
from app.store.engine import make_engine
from app.store.migrations import migrate
from app.store.models import Annotator, Label, Pair, Run
from app.store.validate import SCHEMA


@pytest.fixture
def labeled(app, add_pairs, engine, make_user, clock):
    """Three pairs: two human labels each (ann, bob) and one oracle label on the first."""
    ids = add_pairs(3)
    make_user("ann")
    make_user("bob")
    with Session(engine) as s:
        users = {u.name: u.id for u in s.exec(Annotator.__table__.select()).all()}
        for i, pid in enumerate(ids):
            for name in ("bob", "ann"):
                s.add(
                    Label(
                        pair_id=pid,
                        annotator_id=users[name],
                        choice=["left", "right", "equal"][i],
                        created_at=clock.now,
                        response_ms=900 + i,
                    )
                )
        s.add(
            Label(
                pair_id=ids[0],
                source="oracle",
                oracle_spec="scripted(beta=inf)",
                choice="left",
                created_at=clock.now,
            )
        )
        s.commit()
    return ids


def export_text(engine, **kw) -> str:
    with Session(engine) as s:
        return "".join(datasets.export_lines(s, **kw))


def fresh_engine(tmp_path: Path, name: str):
    e = make_engine(f"sqlite:///{tmp_path / name}")
    migrate(e)
    return e


def test_export_carries_contract_and_is_deterministic(engine, labeled):
    text = export_text(engine)
    lines = text.splitlines()
    assert len(lines) == 7 and text.endswith("\n")
    rec = json.loads(lines[0])
    assert rec["schema"] == SCHEMA and rec["segment_length"] == 8
    assert len(rec["left"]["observations"]) == 8 and len(rec["left"]["observations"][0]) == 24
    assert rec["created_at"] == "2026-12-12T10:00:00Z" and rec["meta"] == {"query": "uniform"}
    assert text == export_text(engine)
    # in the order given (the fixture's labels share one time: then in the order stored)
    assert [json.loads(x)["annotator"] for x in lines] == ["bob", "ann"] * 3 + ["scripted(beta=inf)"]
    assert all(json.loads(x)["source"] == "human" for x in export_text(engine, source="human").splitlines())


def test_export_is_in_the_order_labels_were_given(engine, add_pairs, make_user, clock):
    ids = add_pairs(3)
    make_user("ann")
    with Session(engine) as s:
        ann = s.exec(Annotator.__table__.select().where(Annotator.name == "ann")).first().id
        for minutes, pid in ((5, ids[2]), (1, ids[1]), (9, ids[0])):  # answered last pair first
            at = clock.now + timedelta(minutes=minutes)
            s.add(Label(pair_id=pid, annotator_id=ann, choice="left", created_at=at))
        s.commit()
    lines = [json.loads(x) for x in export_text(engine).splitlines()]
    assert [x["pair_id"] for x in lines] == [ids[1], ids[2], ids[0]]
    assert [x["created_at"] for x in lines] == sorted(x["created_at"] for x in lines)


def test_round_trip_export_import_export(engine, labeled, tmp_path):
    first = export_text(engine)
    other = fresh_engine(tmp_path, "other.sqlite")
    result = datasets.import_jsonl(other, first.splitlines())
    assert (result.pairs_added, result.labels_added) == (3, 7)
    assert export_text(other) == first
    again = datasets.import_jsonl(other, first.splitlines())  # idempotent on pair_id
    assert (again.pairs_added, again.labels_added) == (0, 0)
    with Session(other) as s:
        pair = s.get(Pair, labeled[0])
        assert pair.render_status == "imported" and pair.labels_count == 2
        assert s.get(Run, "run1").method == "imported"
    other.dispose()


def test_file_export_is_atomic(engine, labeled, tmp_path, monkeypatch):
    out = tmp_path / "out" / "labels.jsonl"
    assert datasets.write_export(engine, out) == 7
    good = out.read_text()

    def boom(*a, **k):
        yield '{"partial": true}\n'
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(datasets, "export_lines", boom)
    with pytest.raises(RuntimeError):
        datasets.write_export(engine, out)
    assert out.read_text() == good
    assert [p.name for p in out.parent.iterdir()] == ["labels.jsonl"]  # no temp file left


def _lines(engine) -> list[str]:
    return export_text(engine).splitlines()


BAD_EDITS = [
    (lambda r: r.update(label="up"), "label must be"),
    (lambda r: r.update(schema="preflab.pair/0"), "schema"),
    (lambda r: r.update(env="pong"), "unknown env"),
    (lambda r: r.update(segment_length=9), "shape"),
    (lambda r: r["left"]["observations"].pop(), "shape"),
    (lambda r: r["right"]["actions"][0].append(0.0), "rectangular"),
    (lambda r: r["left"]["true_rewards"].pop(), "shape"),
    (lambda r: r.update(source="pseudo"), "source"),
    (lambda r: r.update(annotator=""), "annotator"),
    (lambda r: r.update(created_at="yesterday"), "ISO"),
    (lambda r: r.update(created_at="2026-12-12T10:00:00"), "time zone"),
    (lambda r: r.update(response_ms=-1), "response_ms"),
    (lambda r: r.update(tags="trap"), "tags"),
    (lambda r: r.update(pair_id=""), "pair_id"),
    (lambda r: r["left"].update(observations="x"), "list"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_EDITS)
def test_bad_line_reports_number_and_writes_nothing(engine, labeled, tmp_path, edit, message):
    lines = _lines(engine)
    rec = json.loads(lines[4])
    edit(rec)
    lines[4] = json.dumps(rec)
    target = fresh_engine(tmp_path, "t.sqlite")
    with pytest.raises(datasets.ImportFailed) as info:
        datasets.import_jsonl(target, lines)
    assert info.value.errors[0][0] == 5 and message in info.value.errors[0][1]
    assert "line 5" in str(info.value)
    with Session(target) as s:
        assert (
            s.exec(Pair.__table__.select()).first() is None
            and s.exec(Label.__table__.select()).first() is None
        )
    target.dispose()


def test_non_finite_and_not_json(engine, labeled, tmp_path):
    lines = _lines(engine)
    lines[0] = lines[0].replace('"observations":[[', '"observations":[[NaN,', 1)
    lines[1] = "{not json"
    lines[2] = lines[2].replace('"meta":{', '"meta":{"x":1e999,', 1)
    with pytest.raises(datasets.ImportFailed) as info:
        datasets.parse_all(lines)
    assert [n for n, _ in info.value.errors] == [1, 2, 3]


def test_conflicting_duplicates(engine, labeled):
    lines = _lines(engine)
    rec = json.loads(lines[0])
    rec["label"] = "right" if rec["label"] != "right" else "left"
    with pytest.raises(datasets.ImportFailed, match="second, different"):
        datasets.parse_all([lines[0], json.dumps(rec)])
    rec = json.loads(lines[0])
    rec["left"]["observations"][0][0] += 1.0
    rec["annotator"] = "carl"
    with pytest.raises(datasets.ImportFailed, match="differs from line 1"):
        datasets.parse_all([lines[0], json.dumps(rec)])


def test_existing_pair_with_other_env_is_refused(engine, labeled):
    rec = json.loads(_lines(engine)[0])
    rec["run_id"] = "another-run"
    with pytest.raises(datasets.ImportFailed, match="already exists"):
        datasets.import_jsonl(engine, [json.dumps(rec)])


def test_spaces_come_from_an_argument(engine, labeled, tmp_path):
    lines = _lines(engine)
    with pytest.raises(datasets.ImportFailed, match="unknown env"):
        datasets.parse_all(lines, spaces={"cheetah_run": (17, 6)})
    assert len(datasets.parse_all(lines, spaces={"walker_walk": (24, 6)})) == 7


def test_mutated_jsonl_clear_error_rows_unchanged(engine, labeled):
    """RELIABILITY 18: random damage → ImportFailed with line numbers, row counts unchanged.

    (Or, when the damage leaves every line valid, a clean import.)
    """
    text = export_text(engine).replace("run1-p", "mut-p")

    def counts():
        with Session(engine) as s:
            return len(s.exec(Pair.__table__.select()).all()), len(s.exec(Label.__table__.select()).all())

    @settings(max_examples=60, deadline=None)
    @given(
        pos=st.integers(0, len(text) - 2),
        cut=st.integers(0, 3),
        junk=st.text(alphabet='{}[]",:0123456789.eE-abcnul \\', max_size=4),
    )
    def check(pos, cut, junk):
        mutated = text[:pos] + junk + text[pos + cut :]
        before = counts()
        try:
            datasets.import_jsonl(engine, mutated.splitlines())
        except datasets.ImportFailed as exc:
            assert exc.errors and all(isinstance(n, int) and n >= 1 and m for n, m in exc.errors)
            assert counts() == before
        # else: the damage left every line valid (e.g. inside a number) and the file went in whole

    check()


def test_a_number_beyond_float32_is_a_line_error_not_a_warning(engine, labeled):
    """Found by the mutation test: 1e39 is finite as JSON but overflows the stored float32."""
    rec = json.loads(_lines(engine)[0])
    rec["left"]["observations"][0][0] = 1e39
    with pytest.raises(datasets.ImportFailed, match="beyond float32"):
        datasets.parse_all([json.dumps(rec)])


def test_swapped_is_optional_and_must_be_a_bool(engine, labeled):
    rec = json.loads(_lines(engine)[0])
    for bad in ("yes", 1, None):
        rec["swapped"] = bad
        if bad is None:
            del rec["swapped"]
            datasets.parse_all([json.dumps(rec)])  # absent: fine (oracle lines, older exports)
            continue
        with pytest.raises(datasets.ImportFailed, match="swapped must be true or false"):
            datasets.parse_all([json.dumps(rec)])
