"""Where a study's trials come from: a simulated study folder, the station database, or an
export. Each gives the study's context (protocol, order policy, seed, versions) and its trial
attempts one at a time (metadata, records, best onset labels), so memory stays per trial.

    with open_source("studies/testing") as src:        # `phrilab simulate --out` folder
        src.context.protocol, [t.meta.condition for t in src.trials()]
    open_source("sqlite:///data/phrilab.db", protocol="Drilling study")   # station database
    open_source("data/phrilab.db")                     # the same, by file
    open_source("exports/study-parquet")      # `phrilab export`: csv/parquet folder, zip, sqlite

A database or export holding several protocols needs `protocol` (id or name); the error
lists them. Sessions and trials follow their ids; participants lacking data are still listed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
import tempfile
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import numpy as np

from analysis.trials import Onset, TrialMeta
from controller.errors import InputError
from controller.wire import RECORD_DTYPE

SQLITE_MAGIC: Final = b"SQLite format 3\0"

SIM_STATUS: Final = {"done": "completed", "aborted": "aborted", "faulted": "faulted"}
"""A simulated trial's outcome as the database's trial status."""


@dataclass
class StudyContext:
    """What the report says about the study besides its numbers."""

    kind: str  # "simulated study", "station database" or "export"
    source: str  # the folder, file or URL (without a password)
    protocol: str
    conditions: list[dict[str, Any]]  # condition snapshots, in protocol order
    repetitions: int
    order_policy: str
    seed: int | None
    protocol_id: int | None = None
    target_depth_m: float | None = None
    software_versions: list[str] = field(default_factory=list)  # of the data
    material: dict[str, Any] | None = None  # simulated studies
    spec: dict[str, Any] | None = None  # simulated studies: the StudySpec
    sessions: list[dict[str, Any]] = field(default_factory=list)  # session, participant, ...
    notes: list[str] = field(default_factory=list)

    @property
    def condition_names(self) -> list[str]:
        return [str(c["name"]) for c in self.conditions]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "source": self.source,
            "protocol": self.protocol,
            "protocol_id": self.protocol_id,
            "conditions": self.conditions,
            "repetitions": self.repetitions,
            "order_policy": self.order_policy,
            "seed": self.seed,
            "target_depth_m": self.target_depth_m,
            "software_versions": self.software_versions,
            "material": self.material,
            "spec": self.spec,
            "sessions": self.sessions,
            "notes": self.notes,
        }


@dataclass
class LoadedTrial:
    meta: TrialMeta
    records: np.ndarray | None  # RECORD_DTYPE; None when nothing was stored
    onsets: dict[str, Onset] | None = None  # the best "driving" / "contact" labels


class StudySource(ABC):
    """A study to analyse; use as a context manager (exports from a zip are unpacked)."""

    context: StudyContext

    @abstractmethod
    def trials(self) -> Iterator[LoadedTrial]: ...

    @property
    def n_trials(self) -> int:
        return 0

    def close(self) -> None:
        return None

    def __enter__(self) -> StudySource:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# ---------------------------------------------------------------------------- simulation


def model_sha256(labels: str | None) -> str | None:
    """SHA-256 of the model file a study's `labels` names (None for oracle, rules, no file)."""
    if not labels or labels in ("oracle", "rules"):
        return None
    path = Path(labels)
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def subtask_source_name(labels: str | None) -> str | None:
    """The trial table's subtask_source for a study's `labels`: oracle, rules, model FILE."""
    if not labels or labels in ("oracle", "rules"):
        return labels
    return f"model {Path(labels).name}"


class SimulatedStudySource(StudySource):
    """A `phrilab simulate --out` folder: study.json and trials/*.phtrial."""

    def __init__(self, folder: Path) -> None:
        from server.importer import read_study

        self.study = read_study(folder)  # validated: order, files, one trial per slot
        manifest = json.loads((self.study.folder / "study.json").read_text(encoding="utf-8"))
        self.manifest = manifest
        spec = dict(manifest["spec"])
        codes = [p["code"] for p in self.study.participants]
        self._session = {code: i + 1 for i, code in enumerate(codes)}
        self._trial_ids = [int(e.get("trial_id", i + 1)) for i, e in enumerate(manifest["trials"])]
        labels = spec.get("labels")
        self._source = subtask_source_name(labels)
        self._sha = model_sha256(labels)
        self.context = StudyContext(
            kind="simulated study",
            source=str(self.study.folder),
            protocol=f"{self.study.name} (simulated, seed {self.study.seed})",
            conditions=self.study.conditions,
            repetitions=self.study.reps,
            order_policy="shared",
            seed=self.study.seed,
            target_depth_m=None,
            software_versions=[self.study.software_version],
            material=manifest.get("material"),
            spec=spec,
            sessions=[
                {
                    "session": self._session[c],
                    "participant": c,
                    "status": "completed",
                    "order": list(self.study.order),
                }
                for c in codes
            ],
        )

    @property
    def n_trials(self) -> int:
        return len(self.study.trials)

    def trials(self) -> Iterator[LoadedTrial]:
        from controller.trialfile import read_trial

        for entry, trial_id in zip(self.study.trials, self._trial_ids, strict=True):
            tf = read_trial(entry.file)
            meta = TrialMeta(
                participant=entry.participant,
                session=self._session[entry.participant],
                condition=entry.condition,
                slot=entry.slot,
                attempt=1,
                status=SIM_STATUS.get(entry.outcome, entry.outcome),
                trial_id=trial_id,
                rep=entry.rep,
                status_reason=tf.trailer.get("reason") if entry.outcome != "done" else None,
                subtask_source=self._source,
                model_sha256=self._sha,
                simulated=True,
            )
            yield LoadedTrial(meta, tf.records, None)


# ---------------------------------------------------------------------------- tables


def _json(value: Any) -> Any:
    if isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


def _choose_protocol(protocols: list[dict[str, Any]], wanted: int | str | None) -> dict[str, Any]:
    if wanted is not None:
        for p in protocols:
            if str(p["id"]) == str(wanted) or p["name"] == wanted:
                return p
        listed = ", ".join(f"{p['id']} {p['name']!r}" for p in protocols) or "none"
        raise InputError(f"protocol: no protocol {wanted!r} with sessions (have: {listed})")
    if len(protocols) == 1:
        return protocols[0]
    if not protocols:
        raise InputError("the data hold no session of any protocol: nothing to analyse")
    listed = "; ".join(f"{p['id']} {p['name']!r}" for p in protocols)
    raise InputError(
        f"protocol: several protocols have sessions, choose one with --protocol ({listed})"
    )


def _arm_sources(events: list[dict[str, Any]]) -> dict[int, str]:
    """Trial id -> the subtask source its arm command named (the operator's 'arm' event)."""
    out: dict[int, str] = {}
    for e in events:
        if e.get("kind") == "operator" and e.get("text") == "arm" and e.get("trial_id"):
            details = _json(e.get("details")) or {}
            source = details.get("source") if isinstance(details, dict) else None
            if source:
                model = details.get("model")
                out[int(e["trial_id"])] = f"{source} {Path(model).name}" if model else source
    return out


def _simulated_labels(notes: Any) -> str | None:
    data = _json(notes)
    if isinstance(data, dict) and isinstance(data.get("simulated"), dict):
        return subtask_source_name(data["simulated"].get("labels"))
    return None


class TableStudySource(StudySource):
    """A study given as rows of the export's entity tables (the database reads into the same
    rows), with a function that returns a trial's records."""

    def __init__(
        self,
        kind: str,
        source: str,
        tables: dict[str, list[dict[str, Any]]],
        records: Callable[[int], np.ndarray],
        protocol: int | str | None,
        onsets: dict[int, dict[str, Onset]],
        notes: list[str] | None = None,
    ) -> None:
        self._records = records
        self._onsets = onsets
        sessions_all = tables["sessions"]
        used = {s["protocol_id"] for s in sessions_all}
        protocols = sorted(
            (p for p in tables["protocols"] if p["id"] in used), key=lambda p: p["id"]
        )
        chosen = _choose_protocol(protocols, protocol)
        pid = chosen["id"]
        sessions = sorted(
            (s for s in sessions_all if s["protocol_id"] == pid), key=lambda s: s["id"]
        )
        codes = {p["id"]: p["code"] for p in tables["participants"]}
        self._sessions = {s["id"]: s for s in sessions}
        self._code = {
            s["id"]: codes.get(s["participant_id"], str(s["participant_id"])) for s in sessions
        }
        self._trials = sorted(
            (t for t in tables["trials"] if t["session_id"] in self._sessions),
            key=lambda t: (t["session_id"], t["slot"], t["attempt"]),
        )
        self._arm = _arm_sources(tables.get("events", []))
        self._gaps: dict[int, int] = {}
        versions = {v["id"]: v["version"] for v in tables.get("software_versions", [])}
        used_versions = {s.get("software_version_id") for s in sessions} | {
            t.get("software_version_id") for t in self._trials
        }
        self.context = StudyContext(
            kind=kind,
            source=source,
            protocol=str(chosen["name"]),
            protocol_id=int(pid),
            conditions=list(_json(chosen["conditions"])),
            repetitions=int(chosen["repetitions"]),
            order_policy=str(chosen["order_policy"]),
            seed=None if chosen.get("seed") is None else int(chosen["seed"]),
            target_depth_m=chosen.get("target_depth_m"),
            software_versions=sorted({versions[v] for v in used_versions if v in versions}),
            sessions=[
                {
                    "session": s["id"],
                    "participant": self._code[s["id"]],
                    "status": s["status"],
                    "simulated": bool(s.get("simulated")),
                    "order": list(_json(s["condition_order"]) or []),
                }
                for s in sessions
            ],
            notes=list(notes or []),
        )

    @property
    def n_trials(self) -> int:
        return len(self._trials)

    def trials(self) -> Iterator[LoadedTrial]:
        for t in self._trials:
            meta = trial_meta(t, self._sessions[t["session_id"]], self._code, self._arm)
            records = self._records(int(t["id"])) if t.get("n_samples") else None
            yield LoadedTrial(meta, records, self._onsets.get(int(t["id"])))


def trial_meta(
    t: dict[str, Any],
    session: dict[str, Any],
    codes: dict[int, str],
    arm_sources: dict[int, str],
) -> TrialMeta:
    """TrialMeta of an export `trials` row: its session row, participant codes by session
    id, and the subtask sources the arm commands named (by trial id)."""
    order = list(_json(session["condition_order"]) or [])
    slot = int(t["slot"])
    condition = str(t["condition_name"])
    rep = order[: slot + 1].count(condition) if slot < len(order) else 0
    sha = t.get("model_sha256")
    source = (
        t.get("subtask_source")
        or arm_sources.get(int(t["id"]))
        or _simulated_labels(t.get("notes"))
    )
    if source is None and sha:
        source = "model"
    return TrialMeta(
        participant=codes.get(t["session_id"], str(session.get("participant_id"))),
        session=int(t["session_id"]),
        condition=condition,
        slot=slot + 1,
        attempt=int(t["attempt"]),
        status=str(t["status"]),
        trial_id=int(t["id"]),
        rep=rep or None,
        invalid=bool(t.get("invalid")),
        invalid_reason=t.get("invalid_reason"),
        subtask_source=source,
        model_sha256=sha,
        simulated=bool(t.get("simulated")),
        n_gaps=int(t.get("n_gaps") or 0),
    )


def trial_metas(tables: dict[str, list[dict[str, Any]]]) -> dict[int, TrialMeta]:
    """TrialMeta of every trial in the export-style tables, by trial id (any protocol)."""
    sessions = {s["id"]: s for s in tables["sessions"]}
    people = {p["id"]: p["code"] for p in tables["participants"]}
    codes = {
        sid: people.get(s["participant_id"], str(s["participant_id"]))
        for sid, s in sessions.items()
    }
    arm = _arm_sources(tables.get("events", []))
    return {
        int(t["id"]): trial_meta(t, sessions[t["session_id"]], codes, arm) for t in tables["trials"]
    }


def best_onsets(rows: list[dict[str, Any]]) -> dict[int, dict[str, Onset]]:
    """Trial id -> {"driving", "contact": Onset} of the labels marked `best`."""
    out: dict[int, dict[str, Onset]] = {}
    for r in rows:
        if not r.get("best"):
            continue
        seq = r.get("onset_seq")
        t_s = r.get("onset_t_s")
        out.setdefault(int(r["trial_id"]), {})[str(r["subtask"])] = Onset(
            None if seq is None else int(seq),
            None if t_s is None or not np.isfinite(t_s) else float(t_s),
            str(r["source"]),
        )
    return out


# ---------------------------------------------------------------------------- database

ENTITY_TABLES: Final = (
    "software_versions",
    "participants",
    "protocols",
    "sessions",
    "trials",
    "labels",
    "events",
)


def database_tables(db: Any) -> dict[str, list[dict[str, Any]]]:
    """The export's entity rows read from a station database session (labels with `best`)."""
    from sqlalchemy import select

    from server.models import (
        Event,
        EventKind,
        Label,
        Participant,
        Protocol,
        SoftwareVersion,
        StudySession,
        Trial,
        best_labels,
    )

    def rows(model: Any, *where: Any) -> list[dict[str, Any]]:
        cols = [c for c in model.__table__.columns if c.name != "data"]
        out = []
        for obj in db.scalars(select(model).where(*where).order_by(model.id)):
            row = {}
            for c in cols:
                v = getattr(obj, c.key)
                row[c.name] = v.value if isinstance(v, Enum) else v
            out.append(row)
        return out

    tables = {
        "software_versions": rows(SoftwareVersion),
        "participants": rows(Participant),
        "protocols": rows(Protocol),
        "sessions": rows(StudySession),
        "trials": rows(Trial),
    }
    ids = [t["id"] for t in tables["trials"]]
    best: set[int] = set()
    for start in range(0, len(ids), 500):
        chosen = best_labels(db, ids[start : start + 500])
        best.update(label.id for by in chosen.values() for label in by.values())
    tables["labels"] = [dict(r, best=r["id"] in best) for r in rows(Label)]
    tables["events"] = rows(Event, Event.kind == EventKind.OPERATOR, Event.text == "arm")
    return tables


class DatabaseSource(TableStudySource):
    """The station database (SQLite or PostgreSQL through server.models), read in one
    session. `DatabaseSource.from_url(url, protocol)` owns its engine and session (closed on
    close); `DatabaseSource.from_session(db, protocol)` borrows a live session (the
    console's), which stays open."""

    def __init__(self, db: Any, protocol: int | str | None, shown: str, engine: Any = None) -> None:
        from server.samples import load_samples

        self.db, self.engine = db, engine
        tables = database_tables(db)
        super().__init__(
            "station database",
            shown,
            tables,
            lambda trial_id: load_samples(db, trial_id),
            protocol,
            best_onsets(tables["labels"]),
        )

    @classmethod
    def from_url(cls, url: str, protocol: int | str | None = None) -> DatabaseSource:
        from server.db import make_engine, make_sessionmaker
        from server.migrate import require_head

        engine = make_engine(url)
        db = None
        try:
            require_head(engine)
            db = make_sessionmaker(engine)()
            return cls(db, protocol, engine.url.render_as_string(hide_password=True), engine)
        except BaseException:
            if db is not None:
                db.close()
            engine.dispose()
            raise

    @classmethod
    def from_session(cls, db: Any, protocol: int | str | None = None) -> DatabaseSource:
        shown = db.get_bind().url.render_as_string(hide_password=True)
        return cls(db, protocol, shown)

    def close(self) -> None:
        if self.engine is not None:
            self.db.close()
            self.engine.dispose()


# ---------------------------------------------------------------------------- exports

SAMPLE_FIELDS: Final = (
    "seq",
    "t_s",
    "x_m",
    "v_mps",
    "v_adm_mps",
    "v_ref_mps",
    "f_int_n",
    "f_h_n",
    "m",
    "b_nspm",
    "alpha",
    "depth_m",
    "energy_j",
    "p_idle",
    "p_driving",
    "p_contact",
    "raw_label",
    "label",
    "truth",
    "phase",
)
"""The record fields the analysis reads back from an export's samples (others stay 0)."""


def records_from_columns(columns: dict[str, np.ndarray]) -> np.ndarray:
    """RECORD_DTYPE records from an export's sample columns (record field names; `trial_id`
    of an export is the database trial and not a record field). Missing fields stay 0."""
    n = len(next(iter(columns.values()))) if columns else 0
    rec = np.zeros(n, dtype=RECORD_DTYPE)
    for name, values in columns.items():
        if name in (RECORD_DTYPE.names or ()) and name != "trial_id":
            a = np.asarray(values)
            if a.dtype == object:
                a = np.array([np.nan if v is None else v for v in a], dtype=np.float64)
            rec[name] = a
    if "controller_trial_id" in columns:
        rec["trial_id"] = np.asarray(columns["controller_trial_id"])
    return rec


class _SampleIndex:
    """An export's samples, held column-wise (analysed fields only), split by trial id."""

    def __init__(self, columns: dict[str, np.ndarray]) -> None:
        trial = np.asarray(columns.pop("trial_id"), dtype=np.int64)
        order = np.argsort(trial, kind="stable")
        self.trial = trial[order]
        self.columns = {k: np.asarray(v)[order] for k, v in columns.items()}

    def records(self, trial_id: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.trial, [trial_id, trial_id + 1])
        return records_from_columns({k: v[lo:hi] for k, v in self.columns.items()})


def _export_manifest(folder: Path) -> dict[str, Any] | None:
    path = folder / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable ({exc})") from None
    return manifest if manifest.get("format") == "phrilab-export" else None


def _csv_types(name: str) -> dict[str, Any]:
    """Column types of an export's CSV table from its layout (inference from the first block
    can guess int for a float column); times and JSON stay text."""
    import pyarrow as pa

    from server.export import Kind, table_columns

    types = {Kind.INT: pa.int64(), Kind.FLOAT: pa.float64(), Kind.BOOL: pa.bool_()}
    try:
        cols = table_columns(name)
    except KeyError:
        return {}
    return {c.name: types.get(c.kind, pa.string()) for c in cols}


def read_export_table(folder: Path, name: str, columns: list[str] | None = None) -> Any:
    """One table of a csv or parquet export folder as a pyarrow Table."""
    pq_path, csv_path = folder / f"{name}.parquet", folder / f"{name}.csv"
    if pq_path.is_file():
        import pyarrow.parquet as pq

        return pq.read_table(pq_path, columns=columns)
    if csv_path.is_file():
        import pyarrow.csv as pcsv

        convert = pcsv.ConvertOptions(
            include_columns=columns, strings_can_be_null=True, column_types=_csv_types(name)
        )
        return pcsv.read_csv(csv_path, convert_options=convert)
    raise InputError(f"{folder}: the export has no {name} table ({name}.csv or {name}.parquet)")


def _rows(table: Any) -> list[dict[str, Any]]:
    return list(table.to_pylist())


class ExportFolderSource(TableStudySource):
    """A csv or parquet export folder (or the zip the API streams, unpacked first)."""

    def __init__(
        self, folder: Path, protocol: int | str | None, scratch: Path | None = None
    ) -> None:
        self.scratch = scratch
        manifest = _export_manifest(folder)
        if manifest is None:
            raise InputError(f"{folder}: no phrilab export manifest.json")
        tables = {name: _rows(read_export_table(folder, name)) for name in ENTITY_TABLES}
        wanted = [*SAMPLE_FIELDS, "trial_id", "controller_trial_id"]
        schema_names = set(manifest.get("columns", {}).get("samples", wanted))
        samples = read_export_table(folder, "samples", [c for c in wanted if c in schema_names])
        index = _SampleIndex({n: samples.column(n).to_numpy() for n in samples.column_names})
        super().__init__(
            "export",
            str(folder),
            tables,
            index.records,
            protocol,
            best_onsets(tables["labels"]),
        )

    def close(self) -> None:
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)


class ExportSqliteSource(TableStudySource):
    """A `phrilab export --format sqlite` file."""

    def __init__(self, path: Path, protocol: int | str | None) -> None:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            con.row_factory = sqlite3.Row
            tables = {
                name: [dict(r) for r in con.execute(f'SELECT * FROM "{name}" ORDER BY id')]
                for name in ENTITY_TABLES
            }
            have = {r[1] for r in con.execute("PRAGMA table_info(samples)")}
            cols = [c for c in ("trial_id", "controller_trial_id", *SAMPLE_FIELDS) if c in have]
            quoted = ", ".join(f'"{c}"' for c in cols)
            con.row_factory = None
            data = con.execute(f"SELECT {quoted} FROM samples ORDER BY trial_id, seq").fetchall()
        finally:
            con.close()
        arr = np.array(data, dtype=np.float64).reshape(len(data), len(cols))
        columns = {c: arr[:, i] for i, c in enumerate(cols)}
        for c in ("trial_id", "seq", "controller_trial_id", "raw_label", "label", "truth", "phase"):
            if c in columns:
                columns[c] = columns[c].astype(np.int64)
        index = _SampleIndex(columns)
        for t in tables["trials"]:
            t["invalid"] = bool(t.get("invalid"))
            t["simulated"] = bool(t.get("simulated"))
        super().__init__(
            "export",
            str(path),
            tables,
            index.records,
            protocol,
            best_onsets(tables["labels"]),
        )


# ---------------------------------------------------------------------------- dispatch


def _sqlite_tables(path: Path) -> set[str]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        con.close()


def _unzip(path: Path) -> tuple[Path, Path]:
    scratch = Path(tempfile.mkdtemp(prefix="phrilab-analyze-"))
    try:
        with zipfile.ZipFile(path) as archive:
            root = scratch.resolve()
            for member in archive.namelist():
                if not (root / member).resolve().is_relative_to(root):
                    raise InputError(f"{path}: member {member!r} would land outside the folder")
            archive.extractall(scratch)
        found = [p.parent for p in scratch.rglob("manifest.json") if _export_manifest(p.parent)]
        if len(found) != 1:
            raise InputError(f"{path}: not a phrilab export zip (no single manifest.json)")
        return found[0], scratch
    except zipfile.BadZipFile:
        shutil.rmtree(scratch, ignore_errors=True)
        raise InputError(f"{path}: not a zip file") from None
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise


def open_source(source: str | Path, protocol: int | str | None = None) -> StudySource:
    """The study at `source`: a simulated study folder, an export (csv/parquet folder, its
    zip, or a sqlite export file), a station database file, or a database URL."""
    text = str(source)
    if "://" in text:
        return DatabaseSource.from_url(text, protocol)
    path = Path(text).expanduser()
    if path.is_dir():
        if (path / "study.json").is_file():
            return SimulatedStudySource(path)
        if _export_manifest(path) is not None:
            return ExportFolderSource(path, protocol)
        raise InputError(
            f"{path}: neither a simulated study (study.json) nor an export (manifest.json)"
        )
    if not path.is_file():
        raise InputError(f"{path}: no such file or folder")
    if zipfile.is_zipfile(path):
        folder, scratch = _unzip(path)
        try:
            return ExportFolderSource(folder, protocol, scratch)
        except BaseException:
            shutil.rmtree(scratch, ignore_errors=True)
            raise
    with path.open("rb") as fh:
        head = fh.read(len(SQLITE_MAGIC))
    if head != SQLITE_MAGIC:
        raise InputError(f"{path}: not a study folder, export, zip or SQLite database file")
    names = _sqlite_tables(path)
    if "samples" in names and "manifest" in names:
        return ExportSqliteSource(path, protocol)
    if "sample_chunks" in names:
        from server.settings import sqlite_url

        return DatabaseSource.from_url(sqlite_url(path), protocol)
    raise InputError(f"{path}: a SQLite file, but neither a phrilab database nor an export")


__all__ = [
    "DatabaseSource",
    "ExportFolderSource",
    "ExportSqliteSource",
    "LoadedTrial",
    "SimulatedStudySource",
    "StudyContext",
    "StudySource",
    "TableStudySource",
    "SIM_STATUS",
    "best_onsets",
    "database_tables",
    "exported_trial",
    "model_sha256",
    "open_source",
    "read_export_table",
    "records_from_columns",
    "subtask_source_name",
    "trial_meta",
    "trial_metas",
]


# ---------------------------------------------------------------------------- one exported trial

EXPORT_SAMPLE_COLUMNS: Final = ("trial_id", "t_s", "v_mps", "f_h_n", "f_int_n")
"""Columns that mark a file as an export's samples table (beside the record fields)."""


def _samples_file(path: Path) -> Path:
    if path.is_dir():
        for name in ("samples.parquet", "samples.csv"):
            if (path / name).is_file():
                return path / name
        raise InputError(f"{path}: no samples.csv or samples.parquet in the folder")
    return path


def _pick_trial(ids: list[int], trial: int | None, path: Path) -> int:
    if not ids:
        raise InputError(f"{path}: the samples table is empty")
    if trial is None:
        if len(ids) > 1:
            shown = ", ".join(map(str, ids[:12])) + (" ..." if len(ids) > 12 else "")
            raise InputError(f"{path}: holds trials {shown}: choose one with --trial ID")
        return ids[0]
    if trial not in ids:
        raise InputError(f"{path}: no samples of trial {trial} (trial_id column)")
    return trial


def exported_trial(
    path: str | Path, trial: int | None = None
) -> tuple[np.ndarray, dict[str, Onset] | None, int]:
    """One trial of an export's samples (samples.csv / samples.parquet, or the export folder):
    its records (RECORD_DTYPE; analysed fields filled), the best onset labels when the export's
    labels table is beside it, and its trial id. `trial` may be left out when the file holds
    one trial only. Reads the file in batches: memory stays per trial."""
    file = _samples_file(Path(path).expanduser())
    if not file.is_file():
        raise InputError(f"{file}: no such file")
    wanted = ["trial_id", "controller_trial_id", *SAMPLE_FIELDS]
    if file.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(file)
        names = set(pf.schema_arrow.names)
        missing = [c for c in EXPORT_SAMPLE_COLUMNS if c not in names]
        if missing:
            raise InputError(f"{file}: not an export's samples (missing {', '.join(missing)})")
        ids = np.unique(pf.read(columns=["trial_id"]).column(0).to_numpy()).tolist()
        chosen = _pick_trial([int(i) for i in ids], trial, file)
        table = pq.read_table(
            file, columns=[c for c in wanted if c in names], filters=[("trial_id", "=", chosen)]
        )
    else:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.csv as pcsv

        header = pcsv.open_csv(file).schema.names
        missing = [c for c in EXPORT_SAMPLE_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{file}: not an export's samples (missing {', '.join(missing)})")
        keep = [c for c in wanted if c in header]
        types = {c: t for c, t in _csv_types("samples").items() if c in keep}
        seen: list[int] = []
        batches = []
        convert = pcsv.ConvertOptions(include_columns=keep, column_types=types)
        reader = pcsv.open_csv(file, convert_options=convert)
        for batch in reader:
            ids_here = np.unique(batch.column("trial_id").to_numpy()).tolist()
            seen.extend(i for i in ids_here if i not in seen)
            target = trial if trial is not None else seen[0]
            mask = pc.equal(batch.column("trial_id"), target)
            batches.append(batch.filter(mask))
        chosen = _pick_trial([int(i) for i in seen], trial, file)
        table = pa.Table.from_batches(batches) if batches else None
        if table is None:
            raise InputError(f"{file}: the samples table is empty")
    columns = {n: table.column(n).to_numpy() for n in table.column_names}
    columns.pop("trial_id", None)
    records = records_from_columns(columns)
    order = np.argsort(records["seq"], kind="stable")
    onsets = None
    if _export_manifest(file.parent) is not None:
        try:
            labels = _rows(read_export_table(file.parent, "labels"))
        except InputError:
            labels = []
        onsets = best_onsets([r for r in labels if r.get("trial_id") == chosen]).get(chosen)
    return records[order], onsets, chosen
