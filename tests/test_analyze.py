"""`phrilab analyze` end to end: simulate a small paper-testing study, analyse it, then check
the outputs against independent computations from R/trials.csv (a dummy-regression ANOVA,
scipy's t interval and paired t-test), and the exclusions, notes and sources on a station
database built to hold every kind of exclusion (SQLite and PostgreSQL), its exports and a
study without C1."""

from __future__ import annotations

import csv
import html
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy import stats
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session
from study_fixtures import tiny_study

from analysis.analyze import OUTPUT_TABLES, analyze_source, analyze_study
from analysis.metrics import METRIC_KEYS, METRIC_UNITS
from analysis.report import report_html
from analysis.studysource import DatabaseSource
from analysis.trials import TRIAL_COLUMN_NAMES
from controller.errors import InputError
from controller.wire import TrialPhase
from phrilab.cli import main
from server.export import export_database, stream_export
from server.importer import import_study
from server.models import StudySession, Trial, TrialStatus
from server.samples import append_samples, load_samples

FIGURES = (
    "sample_trial",
    "time_normalised",
    "metric_bars",
    "spectra",
    "passivity",
    "stability_map",
)


@pytest.fixture(scope="module")
def analyzed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """The issue's command pair on a small study (3 participants, C1-C3, 1 repetition)."""
    root = tmp_path_factory.mktemp("analyze")
    study, out = root / "study", root / "R"
    argv = ["simulate", "--preset", "paper-testing", "--seed", "5", "--participants", "3"]
    argv += ["--reps", "1", "--profile", "fast", "--jobs", "1", "--out", str(study), "--json"]
    assert main(argv) == 0
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["analyze", str(study), "--out", str(out), "--json"]) == 0
    return study, out, json.loads(buf.getvalue())


def _trials_csv(out: Path) -> list[dict[str, str]]:
    with (out / "trials.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _cell_means(rows: list[dict[str, str]], key: str) -> tuple[list[str], list[str], np.ndarray]:
    """Participants x conditions means of the valid trials, from the CSV text."""
    valid = [r for r in rows if r["valid"] == "true"]
    people = sorted({r["participant"] for r in valid})
    conds = sorted({r["condition"] for r in valid})
    y = np.array(
        [
            [
                np.mean(
                    [float(r[key]) for r in valid if (r["participant"], r["condition"]) == (p, c)]
                )
                for c in conds
            ]
            for p in people
        ]
    )
    return people, conds, y


def _dummy_regression_anova(y: np.ndarray) -> tuple[float, float]:
    """F and p of condition from nested least-squares models: y ~ subject + condition against
    y ~ subject, with one-hot (dummy) columns."""
    n, k = y.shape
    subj = np.repeat(np.eye(n), k, axis=0)
    cond = np.tile(np.eye(k), (n, 1))[:, 1:]
    target = y.ravel()

    def rss(x: np.ndarray) -> float:
        beta, *_ = np.linalg.lstsq(x, target, rcond=None)
        return float(((target - x @ beta) ** 2).sum())

    full, reduced = rss(np.hstack([subj, cond])), rss(subj)
    df1, df2 = k - 1, (n - 1) * (k - 1)
    f = ((reduced - full) / df1) / (full / df2)
    return f, float(stats.f.sf(f, df1, df2))


def test_the_json_document_has_exactly_the_issues_keys(analyzed: Any) -> None:
    _, out, doc = analyzed
    assert set(doc) == {"conditions", "anova", "pairwise", "effects"}
    assert json.loads((out / "analysis.json").read_text()) == doc
    assert list(doc["conditions"]) == ["C1", "C2", "C3"]
    for cell in doc["conditions"].values():
        assert set(cell) == {"n_participants", "n_trials", "excluded", *METRIC_KEYS}
        assert cell["n_participants"] == 3 and cell["n_trials"] == 3 and cell["excluded"] == []
        for key in METRIC_KEYS:
            assert set(cell[key]) == {"mean", "ci_low", "ci_high"}
    for key in METRIC_KEYS:
        assert set(doc["anova"][key]) == {"f", "df1", "df2", "p", "p_gg", "eps_gg", "eps_hf"}
        assert [(p["a"], p["b"]) for p in doc["pairwise"][key]] == [
            ("C1", "C2"),
            ("C1", "C3"),
            ("C2", "C3"),
        ]
        assert all(set(p) == {"a", "b", "t", "p_bonferroni", "dz"} for p in doc["pairwise"][key])
        assert doc["effects"][key]["C1"] == 0.0


def test_anova_recomputed_from_trials_csv_matches(analyzed: Any) -> None:
    """The done-when check: F and p from R/trials.csv by a dummy-regression model comparison."""
    _, out, doc = analyzed
    rows = _trials_csv(out)
    for key in METRIC_KEYS:
        _, conds, y = _cell_means(rows, key)
        assert conds == ["C1", "C2", "C3"]
        f, p = _dummy_regression_anova(y)
        a = doc["anova"][key]
        assert a["f"] == pytest.approx(f, rel=1e-9, abs=1e-12), key
        assert a["p"] == pytest.approx(p, rel=1e-9, abs=1e-12), key
        assert (a["df1"], a["df2"]) == (2, 4)


def test_means_intervals_pairwise_and_effects_recomputed_from_trials_csv(analyzed: Any) -> None:
    _, out, doc = analyzed
    rows = _trials_csv(out)
    for key in ("effort_driving_j", "peak_osc_amplitude_contact_mps", "mean_v_driving_mps"):
        _, conds, y = _cell_means(rows, key)
        for j, c in enumerate(conds):
            lo, hi = stats.t.interval(
                0.95, len(y) - 1, loc=y[:, j].mean(), scale=stats.sem(y[:, j])
            )
            cell = doc["conditions"][c][key]
            assert cell["mean"] == pytest.approx(y[:, j].mean(), rel=1e-12)
            assert (cell["ci_low"], cell["ci_high"]) == pytest.approx((lo, hi), rel=1e-9)
            assert doc["effects"][key][c] == pytest.approx(y[:, j].mean() / y[:, 0].mean() - 1)
        for pair in doc["pairwise"][key]:
            i, j = conds.index(pair["a"]), conds.index(pair["b"])
            t = stats.ttest_rel(y[:, i], y[:, j])
            assert pair["t"] == pytest.approx(t.statistic, rel=1e-9)
            assert pair["p_bonferroni"] == pytest.approx(min(1.0, 3 * t.pvalue), rel=1e-9)
            d = y[:, i] - y[:, j]
            assert pair["dz"] == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-9)


def test_the_trial_table_carries_the_metrics_of_phrilab_metrics(analyzed: Any, capsys: Any) -> None:
    study, out, _ = analyzed
    rows = _trials_csv(out)
    assert tuple(rows[0]) == TRIAL_COLUMN_NAMES
    assert TRIAL_COLUMN_NAMES[:9] == (
        "participant", "session", "condition", "slot", "attempt", "valid", "exclusion_reason",
        "subtask_source", "model_sha256",
    )  # fmt: skip
    manifest = json.loads((study / "study.json").read_text())
    entry = manifest["trials"][4]
    capsys.readouterr()
    assert main(["metrics", "--input", str(study / entry["file"]), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    row = next(r for r in rows if (r["participant"], r["slot"]) == (entry["participant"], "2"))
    assert set(metrics) <= set(row)
    assert {k: float(row[k]) for k in metrics} == metrics
    assert row["subtask_source"] == "oracle" and row["valid"] == "true"
    table = pq.read_table(out / "trials.parquet")
    assert table.column_names == list(TRIAL_COLUMN_NAMES)
    field = table.schema.field("effort_driving_j")
    assert field.metadata[b"unit"] == METRIC_UNITS["effort_driving_j"].encode()


def test_every_output_file_is_written(analyzed: Any) -> None:
    _, out, _ = analyzed
    for name in OUTPUT_TABLES:
        assert (out / f"{name}.csv").stat().st_size > 0
    with (out / "dictionary.csv").open(newline="") as f:
        described = {(r["table"], r["column"]) for r in csv.DictReader(f)}
    for name in OUTPUT_TABLES:
        with (out / f"{name}.csv").open(newline="") as f:
            header = next(csv.reader(f))
        assert {(name, c) for c in header} <= described
    for name in FIGURES:
        assert (out / "figures" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / "figures" / f"{name}.svg").read_bytes()[:2000]
    report = (out / "report.html").read_text()
    assert report.count('src="data:image/png;base64,') == len(FIGURES)
    for text in ("Main result", "Against the paper", "order policy", "shared", "seed", "C3"):
        assert text in report
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["study"]["order_policy"] == "shared" and provenance["study"]["seed"] == 5
    assert provenance["anova_participants"] == ["P01", "P02", "P03"]


def test_a_folder_that_is_not_empty_is_refused(analyzed: Any, capsys: Any) -> None:
    study, out, _ = analyzed
    assert main(["analyze", str(study), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_unknown_sources_are_named(tmp_path: Path, capsys: Any) -> None:
    (tmp_path / "x.txt").write_text("hello")
    for source, message in (
        (tmp_path / "missing", "no such file or folder"),
        (tmp_path / "x.txt", "not a study folder, export, zip or SQLite"),
        (tmp_path, "neither a simulated study"),
    ):
        assert main(["analyze", str(source), "--out", str(tmp_path / "out")]) == 2
        assert message in capsys.readouterr().err


# ---------------------------------------------------------------------------- exclusions


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_study(tmp_path_factory.mktemp("tiny"))


def _trial(db: Session, code: str, condition: str, attempt: int = 1) -> Trial:
    for t in db.scalars(select(Trial).join(StudySession).order_by(Trial.id)):
        if (
            t.session.participant.code.endswith(code)
            and t.condition_name == condition
            and t.attempt == attempt
        ):
            return t
    raise LookupError((code, condition, attempt))


def _redo(db: Session, old: Trial, records: np.ndarray) -> Trial:
    new = Trial(
        session_id=old.session_id,
        slot=old.slot,
        attempt=old.attempt + 1,
        condition_name=old.condition_name,
        condition=old.condition,
        status=TrialStatus.COMPLETED,
        target_depth_m=old.target_depth_m,
        simulated=True,
    )
    db.add(new)
    db.flush()
    if len(records):
        append_samples(db, new.id, records)
    return new


def _exclusions(engine: Engine, tiny: Path) -> dict[str, int]:
    """P01: C1 marked invalid, C2 redone (attempt 1 superseded); P02: C2 aborted and its redo
    not run yet, C1 redone but the redo ended before the target (attempt 1 still counts)."""
    import_study(engine, tiny)
    with Session(engine) as db:
        invalid = _trial(db, "P01", "C1")
        invalid.invalid, invalid.invalid_reason = True, "participant sneezed"
        aborted = _trial(db, "P02", "C2")
        aborted.status = TrialStatus.ABORTED
        first = _trial(db, "P01", "C2")
        redo = _redo(db, first, load_samples(db, first.id))
        short_of = _trial(db, "P02", "C1")
        rec = load_samples(db, short_of.id)
        early = _redo(db, short_of, rec[: np.flatnonzero(rec["phase"] >= TrialPhase.TARGET)[0]])
        pending = _redo(db, aborted, rec[:0])
        pending.status = TrialStatus.PENDING
        ids = {
            "pending": pending.id,
            "invalid": invalid.id,
            "aborted": aborted.id,
            "superseded": first.id,
            "redo": redo.id,
            "kept": short_of.id,
            "early": early.id,
        }
        db.commit()
    return ids


def test_exclusions_have_reasons_and_dropped_participants_are_named(
    engine: Engine, tiny: Path
) -> None:
    ids = _exclusions(engine, tiny)
    a = analyze_study(engine.url.render_as_string(hide_password=False), figures=False)
    by_id = {r["trial_id"]: r for r in a.rows}
    assert len(a.rows) == 7
    assert by_id[ids["pending"]]["exclusion_reason"] == (
        "not finished (status pending); no samples recorded"
    )
    assert "1 attempts not run yet (pending): the study is in progress" in a.notes
    assert by_id[ids["invalid"]]["exclusion_reason"] == "marked invalid: participant sneezed"
    assert by_id[ids["aborted"]]["exclusion_reason"] == "aborted"
    assert by_id[ids["superseded"]]["exclusion_reason"] == "superseded by attempt 2"
    assert by_id[ids["early"]]["exclusion_reason"] == "ended before the target depth"
    assert by_id[ids["redo"]]["valid"] and by_id[ids["kept"]]["valid"]
    assert by_id[ids["redo"]]["effort_driving_j"] == by_id[ids["superseded"]]["effort_driving_j"]
    assert by_id[ids["aborted"]]["effort_driving_j"] is None  # no metrics for an aborted trial
    # The operator's invalid mark keeps the numbers visible but out of the statistics.
    assert by_id[ids["invalid"]]["effort_driving_j"] is not None
    doc = a.document
    assert doc["conditions"]["C1"]["n_trials"] == 1 and doc["conditions"]["C2"]["n_trials"] == 1
    reasons = sorted(e["reason"] for c in ("C1", "C2") for e in doc["conditions"][c]["excluded"])
    assert reasons == sorted(
        [
            "marked invalid: participant sneezed",
            "aborted",
            "superseded by attempt 2",
            "ended before the target depth",
        ]
    )
    assert doc["anova"]["effort_driving_j"] is None and doc["pairwise"]["effort_driving_j"] == []
    dropped = next(n for n in a.notes if n.startswith("dropped from the ANOVA"))
    assert "P01 (no valid trial in C1)" in dropped and "P02 (no valid trial in C2)" in dropped
    assert any(n.startswith("no ANOVA: 0 participant(s)") for n in a.notes)
    assert doc["effects"]["effort_driving_j"]["C1"] == 0.0
    page = report_html(a)  # the report names the excluded attempts and the dropped people
    for text in ("marked invalid: participant sneezed", "superseded by attempt 2", dropped):
        assert html.escape(text) in page


def test_every_source_of_one_study_gives_the_same_analysis(
    engine: Engine, tiny: Path, tmp_path: Path, capsys: Any
) -> None:
    """The database, its csv, parquet and sqlite exports and the API's zip agree, and each
    export's trial_table is the analysis's trial table."""
    _exclusions(engine, tiny)
    url = engine.url.render_as_string(hide_password=False)
    reference = analyze_study(url, figures=False)
    with Session(engine) as db:
        export_database(db, "csv", tmp_path / "csv")
    with Session(engine) as db:
        export_database(db, "parquet", tmp_path / "parquet")
    with Session(engine) as db:
        export_database(db, "sqlite", tmp_path / "export.sqlite")
    with Session(engine) as db:
        stream = stream_export(db, "parquet", work_dir=tmp_path / "scratch")
        (tmp_path / "export.zip").write_bytes(b"".join(stream))
    assert zipfile.is_zipfile(tmp_path / "export.zip")
    for source in ("csv", "parquet", "export.sqlite", "export.zip"):
        other = analyze_study(tmp_path / source, figures=False)
        assert other.document == reference.document, source
        assert other.rows == reference.rows, source
        assert other.context.kind == "export"
    with (tmp_path / "csv" / "trial_table.csv").open(newline="") as f:
        exported = list(csv.DictReader(f))
    assert [int(r["trial_id"]) for r in exported] == [r["trial_id"] for r in reference.rows]
    assert [r["exclusion_reason"] or None for r in exported] == [
        r["exclusion_reason"] for r in reference.rows
    ]
    parquet = pq.read_table(tmp_path / "parquet" / "trial_table.parquet").to_pylist()
    assert parquet == reference.rows
    # phrilab metrics on the export's own samples gives the trial table's numbers.
    row = next(r for r in reference.rows if r["valid"])
    for samples in ("csv/samples.csv", "parquet/samples.parquet", "parquet"):
        capsys.readouterr()
        argv = ["metrics", "--input", str(tmp_path / samples), "--trial", str(row["trial_id"])]
        assert main([*argv, "--json"]) == 0
        metrics = json.loads(capsys.readouterr().out)
        assert metrics == {k: row[k] for k in metrics}
    assert main(["metrics", "--input", str(tmp_path / "csv" / "samples.csv")]) == 2
    assert "choose one with --trial" in capsys.readouterr().err


@pytest.fixture(scope="module")
def without_c1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from analysis.study import preset, simulate_study, write_study

    spec = preset("paper-testing", participants=2, reps=1, conditions=("C3", "C2"), profile="fast")
    return write_study(simulate_study(spec, jobs=1), tmp_path_factory.mktemp("c3c2") / "study")


def test_several_protocols_need_a_choice_and_effects_without_c1_use_the_first(
    engine: Engine, tiny: Path, without_c1: Path
) -> None:
    first, second = import_study(engine, tiny), import_study(engine, without_c1)
    url = engine.url.render_as_string(hide_password=False)
    with pytest.raises(InputError, match="several protocols have sessions, choose one") as err:
        analyze_study(url, figures=False)
    assert first.protocol_name in str(err.value) and second.protocol_name in str(err.value)
    with pytest.raises(InputError, match="no protocol 'nope'"):
        analyze_study(url, protocol="nope", figures=False)
    a = analyze_study(url, protocol=second.protocol_name, figures=False)
    assert a.reference == "C3" and a.context.protocol_id == second.protocol_id
    assert any("no condition C1" in n and "C3" in n for n in a.notes)
    assert a.document["effects"]["effort_driving_j"]["C3"] == 0.0
    assert list(a.document["conditions"]) == ["C3", "C2"]
    # The console's way in: a live session, borrowed and left open.
    with Session(engine) as db:
        with DatabaseSource.from_session(db, protocol=first.protocol_id) as src:
            b = analyze_source(src, figures=False)
        assert db.is_active
    assert b.document == analyze_study(url, protocol=str(first.protocol_id), figures=False).document
    assert [p["participant"] for p in b.progress] == first.participant_codes
