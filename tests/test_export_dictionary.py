"""Exports a researcher can open cold: every format carries the trial table, a data dictionary
describing every column of every table (and Parquet fields carry it as metadata), and samples
carry the time since arm; the earlier layout is kept as it was (columns added, none renamed)."""

from __future__ import annotations

import csv
import json
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session
from study_fixtures import tiny_study

from analysis.trials import TRIAL_COLUMN_NAMES
from controller.wire import RECORD_DTYPE
from server.export import FORMAT_VERSION, SOURCES, export_database, sidecar_path
from server.importer import import_study

OLD_SAMPLE_COLUMNS = [
    "trial_id",
    *[("controller_trial_id" if n == "trial_id" else n) for n in RECORD_DTYPE.names or ()],
]


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_study(tmp_path_factory.mktemp("study"))


def _dictionary(path: Path) -> dict[tuple[str, str], tuple[str, str]]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["table", "column", "unit", "meaning"]
    assert all(r["meaning"] for r in rows)
    return {(r["table"], r["column"]): (r["unit"], r["meaning"]) for r in rows}


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_folder_exports_describe_every_column(
    engine: Engine, study: Path, tmp_path: Path, fmt: str
) -> None:
    import_study(engine, study)
    with Session(engine) as db:
        result = export_database(db, fmt, tmp_path / "out")
    manifest = result.manifest
    assert manifest["format_version"] == FORMAT_VERSION == 2
    assert manifest["columns"]["samples"][:-1] == OLD_SAMPLE_COLUMNS
    assert manifest["columns"]["samples"][-1] == "t_since_arm_s"
    assert set(SOURCES) | {"samples", "trial_table", "dictionary"} <= set(manifest["columns"])
    assert manifest["columns"]["trial_table"] == list(TRIAL_COLUMN_NAMES)
    assert manifest["counts"]["trial_table"] == manifest["counts"]["trials"] == 4
    described = _dictionary(result.path / "dictionary.csv")
    wanted = {(t, c) for t, cols in manifest["columns"].items() for c in cols}
    assert wanted == set(described)
    assert "dictionary.csv" in manifest["files"]
    if fmt == "parquet":
        for name, cols in manifest["columns"].items():
            if name == "dictionary":
                continue
            schema = pq.read_schema(result.path / f"{name}.parquet")
            assert schema.names == cols
            for field in schema:
                meta = {k.decode(): v.decode() for k, v in (field.metadata or {}).items()}
                assert (meta["unit"], meta["meaning"]) == described[(name, field.name)]
        samples = pq.read_table(result.path / "samples.parquet").to_pydict()
    else:
        with (result.path / "samples.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        samples = {k: [float(r[k]) for r in rows] for k in ("trial_id", "t_s", "t_since_arm_s")}
    trial = np.asarray(samples["trial_id"])
    t = np.asarray(samples["t_s"], dtype=float)
    since = np.asarray(samples["t_since_arm_s"], dtype=float)
    for tid in np.unique(trial):
        sel = trial == tid
        assert since[sel][0] == 0.0
        np.testing.assert_array_equal(since[sel], t[sel] - t[sel][0])
    with (result.path / f"trial_table.{'csv' if fmt == 'csv' else 'parquet'}").open("rb") as f:
        assert f.read(4) in (b'"par', b"PAR1")


def test_sqlite_export_has_the_trial_table_and_the_dictionary(
    engine: Engine, study: Path, tmp_path: Path
) -> None:
    import_study(engine, study)
    with Session(engine) as db:
        result = export_database(db, "sqlite", tmp_path / "x.sqlite")
    con = sqlite3.connect(result.path)
    try:
        rows = con.execute('SELECT "table", "column", unit, meaning FROM dictionary').fetchall()
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        for name in tables:
            cols = [r[1] for r in con.execute(f'PRAGMA table_info("{name}")')]
            assert {(name, c) for c in cols} <= {(r[0], r[1]) for r in rows}, name
        valid = con.execute("SELECT count(*) FROM trial_table WHERE valid = 1").fetchone()[0]
        samples = np.array(
            con.execute(
                "SELECT trial_id, t_s, t_since_arm_s FROM samples ORDER BY trial_id, seq"
            ).fetchall()
        )
    finally:
        con.close()
    assert valid == 4
    for tid in np.unique(samples[:, 0]):
        t, since = samples[samples[:, 0] == tid, 1], samples[samples[:, 0] == tid, 2]
        np.testing.assert_array_equal(since, t - t[0])
    side = json.loads(sidecar_path(result.path).read_text())
    assert side["counts"]["dictionary"] == len(rows)
