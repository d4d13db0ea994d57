"""Exports, re-read without phrilab: SQLite with the stdlib `sqlite3`, Parquet with pyarrow,
CSV with the `csv` module. A tiny simulated study plus one recorded session (random records
with a NaN, an infinity and a seq gap; an event, a model, labels of several sources) go in;
counts must match the database, samples the trial files value for value, and the manifest's
hashes the files. Runs on SQLite and PostgreSQL."""

from __future__ import annotations

import base64
import csv
import hashlib
import io
import json
import sqlite3
import warnings
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi import FastAPI
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session
from study_fixtures import row_counts, tiny_study

from controller.errors import InputError
from controller.trialfile import read_trial
from controller.wire import RECORD_DTYPE, TrialPhase, empty_records
from server.db import make_sessionmaker
from server.export import (
    SOURCES,
    ExportFormat,
    export_database,
    sidecar_path,
    stream_export,
    table_columns,
)
from server.importer import import_study
from server.models import (
    ClassifierModel,
    Event,
    EventKind,
    Label,
    LabelSource,
    Participant,
    Protocol,
    StudySession,
    Subtask,
    Trial,
    TrialStatus,
)
from server.orders import OrderPolicy
from server.samples import append_samples
from server.settings import get_settings

with warnings.catch_warnings():  # starlette asks for httpx2; httpx is what is installed
    warnings.simplefilter("ignore", UserWarning)
    from fastapi.testclient import TestClient

ENTITY_DB_TABLE = {name: table.name for name, table in SOURCES.items()}
RECORD_FIELDS = list(RECORD_DTYPE.names or ())
TOKEN = "operator-secret"


@pytest.fixture(scope="session")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_study(tmp_path_factory.mktemp("study"))


@dataclass
class Loaded:
    engine: Engine
    expected: dict[int, np.ndarray]  # database trial id -> the records it must export
    recorded_session_id: int
    recorded_trial_id: int
    simulated_session_ids: list[int]
    manual_label_id: int
    overruled_label_id: int


def random_records(seqs: np.ndarray) -> np.ndarray:
    """Records with every field filled, plus a NaN and an infinity."""
    rng = np.random.default_rng(5)
    rec = empty_records(len(seqs))
    rec["seq"] = seqs
    rec["t_s"] = seqs / 500.0
    rec["trial_id"] = 41
    for name in RECORD_FIELDS[3:]:
        kind = RECORD_DTYPE.fields[name][0]  # type: ignore[index]
        if kind.kind == "f":
            rec[name] = rng.normal(size=len(seqs)) * 10.0 ** rng.integers(-8, 4)
        elif kind.kind == "u":
            rec[name] = rng.integers(0, 2**31, size=len(seqs))
        else:
            rec[name] = rng.integers(-1, 3, size=len(seqs))
    rec["f_h_n"][3] = np.nan
    rec["v_mps"][5] = np.inf
    return rec


@pytest.fixture
def loaded(engine: Engine, study: Path) -> Loaded:
    result = import_study(engine, study)
    entries = sorted(
        json.loads((study / "study.json").read_text())["trials"],
        key=lambda t: (t["participant"], t["slot"]),
    )
    expected = {
        tid: read_trial(study / e["file"]).records
        for tid, e in zip(result.trial_ids, entries, strict=True)
    }
    with make_sessionmaker(engine).begin() as db:
        conditions = db.scalars(select(Protocol)).one().conditions[:1]
        person = Participant(code="P01", age=31, consented_at=datetime(2024, 3, 1, 9, tzinfo=UTC))
        protocol = Protocol(
            name="recorded",
            conditions=conditions,
            repetitions=1,
            order_policy=OrderPolicy.SHARED,
            seed=3,
            locked=True,
        )
        model = ClassifierModel.from_bytes("mlp", b"\x01model bytes", metrics={"f1": 0.9})
        session = StudySession(
            participant=person,
            protocol=protocol,
            condition_order=["C1"],
            order_seed=3,
            order_inputs={"policy": "shared"},
            station="bench-1",
        )
        db.add_all([session, model])
        db.flush()
        trial = Trial(
            session_id=session.id,
            slot=0,
            condition_name="C1",
            condition=conditions[0],
            status=TrialStatus.COMPLETED,
            target_depth_m=0.005,
            model_id=model.id,
            model_sha256=model.sha256,
            controller_trial_id=41,
            started_at=datetime(2024, 3, 1, 9, 5, 0, 123456, tzinfo=UTC),
        )
        db.add(trial)
        db.flush()
        seqs = np.concatenate([np.arange(0, 700), np.arange(720, 1500)]).astype(np.uint64)
        records = random_records(seqs)
        append_samples(db, trial.id, records[:400])
        append_samples(db, trial.id, records[400:])  # the seq jump becomes a gap
        expected[trial.id] = records
        db.add(
            Event(
                trial_id=trial.id,
                session_id=session.id,
                seq=500,
                t_s=1.0,
                kind=EventKind.PHASE,
                code=int(TrialPhase.DRIVING),
                details={"from": 2},
            )
        )
        db.add(
            Label(
                trial_id=trial.id,
                subtask=Subtask.DRIVING,
                onset_seq=300,
                source=LabelSource.AUTO,
                author="rules",
            )
        )
        # A researcher corrects the truth of the first simulated trial: manual wins.
        first_sim = result.trial_ids[0]
        truth = db.scalars(
            select(Label).where(Label.trial_id == first_sim, Label.subtask == Subtask.CONTACT)
        ).one()
        manual = Label(
            trial_id=first_sim,
            subtask=Subtask.CONTACT,
            onset_t_s=2.5,
            source=LabelSource.MANUAL,
            author="AB",
            note="looked again",
        )
        db.add(manual)
        db.flush()
        return Loaded(
            engine, expected, session.id, trial.id, result.session_ids, manual.id, truth.id
        )


def db_counts(engine: Engine) -> dict[str, int]:
    rows = row_counts(engine)
    counts = {name: rows[table] for name, table in ENTITY_DB_TABLE.items()}
    with Session(engine) as db:
        counts["samples"] = sum(db.scalars(select(Trial.n_samples)))
    return counts


def check_manifest_hashes(folder: Path, manifest: dict[str, Any]) -> None:
    listed = set(manifest["files"])
    assert listed == {p.name for p in folder.iterdir()} - {"manifest.json"}
    for name, info in manifest["files"].items():
        data = (folder / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == info["sha256"]
        assert len(data) == info["bytes"]


def check_samples(columns: dict[str, np.ndarray], expected: dict[int, np.ndarray]) -> None:
    """`columns`: samples as read back (name -> array over all rows, NaN for NULL)."""
    trial_ids = columns["trial_id"].astype(np.int64)
    assert sorted(set(trial_ids.tolist())) == sorted(expected)
    for tid, records in expected.items():
        rows = trial_ids == tid
        for name in RECORD_FIELDS:
            got = columns["controller_trial_id" if name == "trial_id" else name][rows]
            want = records[name]
            if want.dtype.kind == "f":
                # float32 fields compare as float32: their shortest text reads back exactly.
                got = np.asarray(got, dtype=np.float64).astype(want.dtype)
            else:
                got = np.asarray(got).astype(want.dtype)
            np.testing.assert_array_equal(got, want, err_msg=f"trial {tid} field {name}")


def test_sqlite_export_reads_back_with_sqlite3(loaded: Loaded, tmp_path: Path) -> None:
    out = tmp_path / "study.sqlite"
    with Session(loaded.engine) as db:
        result = export_database(db, "sqlite", out)
    assert result.files == [out, sidecar_path(out)]
    side = json.loads(sidecar_path(out).read_text())
    assert side["files"]["study.sqlite"]["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()

    con = sqlite3.connect(f"file:{out}?mode=ro", uri=True)
    counts = db_counts(loaded.engine)
    for name, n in counts.items():
        assert con.execute(f'SELECT count(*) FROM "{name}"').fetchone()[0] == n, name
    manifest = dict(con.execute("SELECT key, value FROM manifest"))
    assert manifest["format"] == "phrilab-export"
    assert manifest["schema.db_revision"] == side["schema"]["db_revision"] is not None
    assert all(int(manifest[f"counts.{k}"]) == v for k, v in counts.items())
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # one plain file
    index = [r for r in con.execute("PRAGMA index_list(samples)")]
    assert any(
        [c[2] for c in con.execute(f"PRAGMA index_info({r[1]})")] == ["trial_id", "seq"]
        for r in index
    )

    # Real columns: a query joins tables and reads numbers, not blobs.
    cursor = con.execute("SELECT * FROM samples ORDER BY trial_id, seq")
    names = [d[0] for d in cursor.description]
    rows = cursor.fetchall()
    columns = {
        n: np.array([np.nan if r[i] is None else r[i] for r in rows]) for i, n in enumerate(names)
    }
    check_samples(columns, loaded.expected)  # NaN is stored as NULL (SQLite has no NaN)
    nulls = con.execute("SELECT count(*) FROM samples WHERE f_h_n IS NULL").fetchone()[0]
    assert nulls == 1

    sim = con.execute(
        "SELECT count(*) FROM trials t JOIN sessions s ON s.id = t.session_id "
        "JOIN participants p ON p.id = t.participant_id "
        "WHERE t.simulated = 1 AND s.simulated = 1 AND p.code LIKE 'SIM-%'"
    ).fetchone()[0]
    assert sim == 4
    assert con.execute("SELECT name FROM phases WHERE code = 7").fetchone() == ("done",)
    assert con.execute("SELECT name FROM subtasks WHERE code = -1").fetchone() == ("unknown",)
    started = con.execute(
        "SELECT started_at FROM trials WHERE session_id = ?", (loaded.recorded_session_id,)
    ).fetchone()[0]
    assert started == "2024-03-01 09:05:00.123456Z"
    assert con.execute("SELECT julianday(?)", (started,)).fetchone()[0] is not None
    details = con.execute("SELECT json_extract(details, '$.from') FROM events").fetchone()[0]
    assert details == 2
    best = dict(con.execute("SELECT id, best FROM labels"))
    assert best[loaded.manual_label_id] == 1 and best[loaded.overruled_label_id] == 0
    model_cols = [r[1] for r in con.execute("PRAGMA table_info(models)")]
    assert "data" not in model_cols and "sha256" in model_cols
    gap = con.execute("SELECT first_seq, last_seq FROM sample_gaps").fetchall()
    assert gap == [(700, 719)]
    con.close()


def test_parquet_export_reads_back_with_pyarrow(loaded: Loaded, tmp_path: Path) -> None:
    out = tmp_path / "pq"
    with Session(loaded.engine) as db:
        result = export_database(db, ExportFormat.PARQUET, out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest == result.manifest
    check_manifest_hashes(out, manifest)
    for name, n in db_counts(loaded.engine).items():
        assert pq.read_metadata(out / f"{name}.parquet").num_rows == n, name
        assert manifest["counts"][name] == n
    samples = pq.read_table(out / "samples.parquet")
    assert samples.schema.field("f_h_n").type == "double"
    assert samples.schema.field("p_idle").type == "float"  # record types kept
    check_samples({n: samples[n].to_numpy() for n in samples.column_names}, loaded.expected)
    labels = pq.read_table(out / "labels.parquet").to_pylist()
    by_id = {row["id"]: row for row in labels}
    assert by_id[loaded.manual_label_id]["best"] and not by_id[loaded.overruled_label_id]["best"]
    participants = pq.read_table(out / "participants.parquet").to_pylist()
    real = next(p for p in participants if p["code"] == "P01")
    assert real["consented_at"] == datetime(2024, 3, 1, 9, tzinfo=UTC)


def test_csv_export_reads_back_with_the_csv_module(loaded: Loaded, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    with Session(loaded.engine) as db:
        export_database(db, "csv", out)
    manifest = json.loads((out / "manifest.json").read_text())
    check_manifest_hashes(out, manifest)

    def read(name: str) -> list[dict[str, str]]:
        with (out / f"{name}.csv").open(newline="") as f:
            return list(csv.DictReader(f))

    for name, n in db_counts(loaded.engine).items():
        if name != "samples":
            assert len(read(name)) == n, name
    rows = read("samples")
    assert len(rows) == manifest["counts"]["samples"]
    columns = {n: np.array([float(r[n]) for r in rows]) for n in rows[0]}
    for n in ("trial_id", "seq", "safety_flags", "robot_seq"):  # integers exactly, not floats
        columns[n] = np.array([int(r[n]) for r in rows])
    check_samples(columns, loaded.expected)
    trials = read("trials")
    assert {t["simulated"] for t in trials} == {"true", "false"}
    sim_condition = json.loads(next(t for t in trials if t["simulated"] == "true")["condition"])
    assert sim_condition["name"] in ("C1", "C2")
    assert [c.name for c in table_columns("trials")] == list(trials[0])


def test_session_filter_exports_only_what_the_sessions_refer_to(
    loaded: Loaded, tmp_path: Path
) -> None:
    keep = loaded.simulated_session_ids[1]
    out = tmp_path / "one.sqlite"
    with Session(loaded.engine) as db:
        export_database(db, "sqlite", out, session_ids=[keep])
        own_trials = set(db.scalars(select(Trial.id).where(Trial.session_id == keep)))
        person = db.get(StudySession, keep).participant_id  # type: ignore[union-attr]
    con = sqlite3.connect(out)
    assert [r[0] for r in con.execute("SELECT id FROM sessions")] == [keep]
    assert {r[0] for r in con.execute("SELECT id FROM trials")} == own_trials
    assert {r[0] for r in con.execute("SELECT DISTINCT trial_id FROM samples")} == own_trials
    assert [r[0] for r in con.execute("SELECT id FROM participants")] == [person]
    assert con.execute("SELECT count(*) FROM protocols").fetchone()[0] == 1
    assert con.execute("SELECT count(*) FROM models").fetchone()[0] == 0  # not used by it
    n = sum(len(loaded.expected[t]) for t in own_trials)
    assert con.execute("SELECT count(*) FROM samples").fetchone()[0] == n
    assert dict(con.execute("SELECT key, value FROM manifest"))["sessions"] == f"[{keep}]"
    con.close()
    with Session(loaded.engine) as db, pytest.raises(InputError, match="no session with id 999"):
        export_database(db, "csv", tmp_path / "none", session_ids=[keep, 999])
    assert not (tmp_path / "none").exists()


def test_existing_outputs_are_never_overwritten(loaded: Loaded, tmp_path: Path) -> None:
    taken = tmp_path / "taken.sqlite"
    taken.write_bytes(b"precious")
    side_taken = tmp_path / "b.sqlite"
    sidecar_path(side_taken).write_text("{}")
    folder = tmp_path / "full"
    folder.mkdir()
    (folder / "notes.txt").write_text("precious")
    empty = tmp_path / "empty"
    empty.mkdir()
    with Session(loaded.engine) as db:
        for fmt, out in (("sqlite", taken), ("sqlite", side_taken), ("csv", folder)):
            with pytest.raises(InputError, match="overwrite"):
                export_database(db, fmt, out)
        with pytest.raises(InputError, match="unknown export format"):
            export_database(db, "xlsx", tmp_path / "x")
        export_database(db, "parquet", empty)  # an empty folder may be filled
    assert taken.read_bytes() == b"precious" and not side_taken.exists()
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
    assert (empty / "manifest.json").exists()
    # Nothing half-written is left behind (temporary names start with a dot).
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_zip_stream_comes_in_bounded_pieces_and_cleans_up(loaded: Loaded, tmp_path: Path) -> None:
    chunk = 64 * 1024
    with Session(loaded.engine) as db:
        stream = stream_export(db, "csv", work_dir=tmp_path / "scratch", chunk_bytes=chunk)
    pieces = list(stream)
    assert len(pieces) > 3 and max(len(p) for p in pieces) <= 2 * chunk + 4096
    assert list((tmp_path / "scratch").iterdir()) == []
    archive = zipfile.ZipFile(io.BytesIO(b"".join(pieces)))
    names = archive.namelist()
    assert names[0].endswith("/manifest.json")
    manifest = json.loads(archive.read(names[0]))
    for name in names[1:]:
        data = archive.read(name)
        assert hashlib.sha256(data).hexdigest() == manifest["files"][name.split("/")[1]]["sha256"]


@pytest.fixture
def client(loaded: Loaded, tmp_path: Path) -> TestClient:
    from server.routes.export import router

    app = FastAPI()
    app.include_router(router, prefix="/api")  # as server.app mounts it
    app.state.sessionmaker = make_sessionmaker(loaded.engine)
    app.state.operator_token = get_settings(operator_token=TOKEN).operator_token  # SecretStr
    app.state.settings = get_settings(data_dir=tmp_path / "data")
    return TestClient(app)


def test_api_export_also_finds_the_station_of_server_app(loaded: Loaded, tmp_path: Path) -> None:
    from types import SimpleNamespace

    from server.routes.export import router

    app = FastAPI()
    app.include_router(router, prefix="/api")
    app.state.operator_token = TOKEN  # a plain str, as server.app sets it
    app.state.station = SimpleNamespace(
        sessions=make_sessionmaker(loaded.engine), data_dir=tmp_path / "station"
    )
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = TestClient(app).get("/api/export", params={"format": "csv"}, headers=auth)
    assert r.status_code == 200
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert any(n.endswith("/samples.csv") for n in names)
    assert list((tmp_path / "station" / "exports").iterdir()) == []


def test_api_export_needs_the_operator_token(client: TestClient) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
        response = client.get("/api/export", params={"format": "sqlite"}, headers=headers)
        assert response.status_code == 401
        assert response.headers["www-authenticate"] == "Bearer"


def test_api_export_streams_a_readable_sqlite_file(
    client: TestClient, loaded: Loaded, tmp_path: Path
) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with client.stream("GET", "/api/export", params={"format": "sqlite"}, headers=auth) as r:
        assert r.status_code == 200
        assert r.headers["content-type"] == "application/vnd.sqlite3"
        assert "attachment" in r.headers["content-disposition"]
        body = b"".join(r.iter_bytes())
    assert int(r.headers["content-length"]) == len(body)
    digest = hashlib.sha256(body).digest()
    assert r.headers["repr-digest"] == f"sha-256=:{base64.b64encode(digest).decode()}:"
    path = tmp_path / "got.sqlite"
    path.write_bytes(body)
    con = sqlite3.connect(path)
    assert con.execute("SELECT count(*) FROM samples").fetchone()[0] == sum(
        len(r) for r in loaded.expected.values()
    )
    con.close()
    assert list((tmp_path / "data" / "exports").iterdir()) == []  # scratch removed


def test_api_export_streams_a_parquet_zip_and_filters(client: TestClient, loaded: Loaded) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    keep = loaded.recorded_session_id
    r = client.get("/api/export", params={"format": "parquet", "session": keep}, headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    archive = zipfile.ZipFile(io.BytesIO(r.content))
    folder = archive.namelist()[0].split("/")[0]
    samples = pq.read_table(io.BytesIO(archive.read(f"{folder}/samples.parquet")))
    assert set(samples["trial_id"].to_pylist()) == {loaded.recorded_trial_id}
    assert samples.num_rows == len(loaded.expected[loaded.recorded_trial_id])
    manifest = json.loads(archive.read(f"{folder}/manifest.json"))
    assert manifest["sessions"] == [keep]

    bad = client.get("/api/export", params={"format": "csv", "session": 999}, headers=auth)
    assert bad.status_code == 400 and "999" in bad.json()["detail"]
    unknown = client.get("/api/export", params={"format": "xlsx"}, headers=auth)
    assert unknown.status_code == 422


def test_export_reads_one_snapshot_while_others_write(loaded: Loaded) -> None:
    from server.export import _begin_snapshot

    def n_participants(db: Session) -> int:
        return len(db.scalars(select(Participant.id)).all())

    with Session(loaded.engine) as reader:
        _begin_snapshot(reader)
        before = n_participants(reader)
        with make_sessionmaker(loaded.engine).begin() as writer:  # a recording goes on
            writer.add(Participant(code="P77"))
        assert n_participants(reader) == before  # the export does not see it
    with Session(loaded.engine) as fresh:
        assert n_participants(fresh) == before + 1  # and the reader left no lock behind


def test_cli_export_and_import(
    engine: Engine, db_url: str, study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from phrilab.cli import main
    from phrilab.commands import import_

    parser = argparse.ArgumentParser()
    import_.configure(parser)
    assert import_.run(parser.parse_args([str(study), "--database-url", db_url])) == 0
    assert "4 trials" in capsys.readouterr().out
    out = tmp_path / "cli.sqlite"
    args = ["export", "--format", "sqlite", "--out", str(out), "--database-url", db_url]
    assert main(args) == 0
    assert "4 trials" in capsys.readouterr().out
    assert main(args) == 2  # refused: exists
    assert "never overwrites" in capsys.readouterr().err
    con = sqlite3.connect(out)
    assert con.execute("SELECT count(*) FROM trials WHERE simulated = 1").fetchone()[0] == 4
    con.close()
