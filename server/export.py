"""Export the trial database as plain files a researcher opens without phrilab.

    result = export_database(db, "sqlite", "study.sqlite")            # one SQLite file
    result = export_database(db, "parquet", "study-parquet", session_ids=[3])
    stream = stream_export(db, "csv", work_dir=data_dir)               # the API: zip chunks

Formats (layouts and every column in docs/export.md):

- `sqlite`: ONE SQLite file of plain tables with real columns (sqlite3 shell, pandas, R),
  one long `samples` table indexed on (trial_id, seq), lookup tables for the integer codes,
  a `manifest` table, and a `PATH.manifest.json` sidecar holding the file's SHA-256.
- `csv`, `parquet`: a folder with one file per table, one long `samples` file and
  `manifest.json` (counts, versions and the SHA-256 of every file).

Every format also holds `trial_table` (one row per trial attempt: whether it counts, why not,
and the paper's metrics, as `phrilab analyze` writes them: analysis.trials) and a data
dictionary (`dictionary.csv`, a `dictionary` table in SQLite; Parquet fields also carry their
unit and meaning as metadata: server.dictionary). Samples carry `t_since_arm_s`.

Everything is processed trial by trial (samples are decoded chunk by chunk and written
straight out), so memory stays bounded whatever the study's size. The whole export reads one
database snapshot. Outputs are built under a temporary name and linked or renamed into place:
an existing file or non-empty folder is never overwritten, and a failed export leaves nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import sqlite3
import tempfile
import uuid
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any, Final

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    ColumnElement,
    Float,
    Integer,
    LargeBinary,
    Select,
    String,
    Table,
    or_,
    select,
)
from sqlalchemy.orm import Session

from analysis.trials import TRIAL_COLUMNS, evaluate_trial, mark_superseded
from controller import __version__
from controller import subtask as subtasks
from controller.errors import InputError
from controller.wire import RECORD_DTYPE, SCHEMA_VERSION, SafetyFlag, TrialPhase
from server.dictionary import describe, dictionary_rows
from server.models import (
    ClassifierModel,
    Event,
    Label,
    Participant,
    Protocol,
    SampleGap,
    SoftwareVersion,
    StudySession,
    Trial,
    UTCDateTime,
    best_labels,
)
from server.samples import iter_samples

FORMAT_VERSION: Final = 2
"""Version of the export layout (tables, columns, manifest keys); bumped when they change.
2: trial_table, dictionary and samples.t_since_arm_s added (nothing renamed or removed)."""

CHUNK_BYTES: Final = 1 << 20
"""Piece size when streaming an export, bytes."""

BATCH_ROWS: Final = 10_000
"""Entity rows fetched and written per batch."""

PARQUET_ROW_GROUP_ROWS: Final = 65_536
"""Samples per Parquet row group (~9 MB in memory); trials are never split across files."""

PARQUET_COMPRESSION: Final = "zstd"


class ExportFormat(StrEnum):
    SQLITE = "sqlite"
    CSV = "csv"
    PARQUET = "parquet"


def parse_format(fmt: ExportFormat | str) -> ExportFormat:
    """The format named `fmt`; InputError listing the formats otherwise."""
    try:
        return ExportFormat(fmt)
    except ValueError:
        allowed = ", ".join(f.value for f in ExportFormat)
        raise InputError(f"unknown export format {fmt!r} (one of {allowed})") from None


class Kind(StrEnum):
    """Portable column types (SQLite type / Arrow type / CSV text)."""

    INT = "int"  # INTEGER / int64 / decimal
    FLOAT = "float"  # REAL / float64 / shortest round-trip decimal
    BOOL = "bool"  # INTEGER 0/1 / bool / true, false
    TEXT = "text"  # TEXT / string / text
    TIME = "time"  # TEXT "YYYY-MM-DD HH:MM:SS.ffffffZ" / timestamp[us, UTC] / same text
    JSON = "json"  # TEXT holding JSON / string / JSON text


@dataclass(frozen=True)
class Column:
    name: str
    kind: Kind
    references: str | None = None  # "table" whose id this column holds
    primary_key: bool = False


# ---------------------------------------------------------------------------- the layout

SOURCES: Final[dict[str, Table]] = {
    "software_versions": SoftwareVersion.__table__,  # type: ignore[dict-item]
    "participants": Participant.__table__,  # type: ignore[dict-item]
    "protocols": Protocol.__table__,  # type: ignore[dict-item]
    "models": ClassifierModel.__table__,  # type: ignore[dict-item]
    "sessions": StudySession.__table__,  # type: ignore[dict-item]
    "trials": Trial.__table__,  # type: ignore[dict-item]
    "labels": Label.__table__,  # type: ignore[dict-item]
    "sample_gaps": SampleGap.__table__,  # type: ignore[dict-item]
    "events": Event.__table__,  # type: ignore[dict-item]
}
"""Exported entity tables (export name -> database table), parents before children. Blob
columns (a model's file) are left out; everything else is exported as stored."""

EXPORT_NAME: Final = {table.name: name for name, table in SOURCES.items()}

LOOKUP_TABLES: Final = ("subtasks", "phases", "safety_flags")

DERIVED_TABLES: Final = ("trial_table", "dictionary")
"""Tables computed from the others: the trial table (analysis.trials) and the dictionary."""

SAMPLE_RENAMES: Final = {"trial_id": "controller_trial_id"}
"""Record fields renamed in `samples` (its `trial_id` is the database trial's id)."""


def _kind(column: Any) -> Kind | None:
    """The export kind of a database column; None for blobs (not exported)."""
    type_ = column.type
    if isinstance(type_, LargeBinary):
        return None
    if isinstance(type_, UTCDateTime):
        return Kind.TIME
    if isinstance(type_, Boolean):
        return Kind.BOOL
    if isinstance(type_, Integer):
        return Kind.INT
    if isinstance(type_, Float):
        return Kind.FLOAT
    if isinstance(type_, JSON):
        return Kind.JSON
    if isinstance(type_, String):  # also Text and the enumerations
        return Kind.TEXT
    raise TypeError(f"column {column} has a type the export does not know: {type_!r}")


def table_columns(name: str) -> tuple[Column, ...]:
    """Columns of an exported table, in file order."""
    if name in SOURCES:
        out = []
        for c in SOURCES[name].columns:
            kind = _kind(c)
            if kind is None:
                continue
            refs = [EXPORT_NAME[fk.column.table.name] for fk in c.foreign_keys]
            out.append(Column(c.name, kind, refs[0] if refs else None, bool(c.primary_key)))
            if name == "trials" and c.name == "session_id":
                # Denormalised for analysis: one join fewer to group trials by person.
                out.append(Column("participant_id", Kind.INT, "participants"))
        if name == "labels":
            out.append(Column("best", Kind.BOOL))  # the label that counts (models.best_labels)
        return tuple(out)
    if name in LOOKUP_TABLES:
        return (Column("code", Kind.INT, primary_key=True), Column("name", Kind.TEXT))
    if name == "samples":
        return SAMPLE_COLUMNS
    if name == "manifest":
        return (Column("key", Kind.TEXT, primary_key=True), Column("value", Kind.TEXT))
    if name == "trial_table":
        kinds = {"int": Kind.INT, "float": Kind.FLOAT, "bool": Kind.BOOL, "text": Kind.TEXT}
        return tuple(
            Column(c.name, kinds[c.kind], "trials" if c.name == "trial_id" else None)
            for c in TRIAL_COLUMNS
        )
    if name == "dictionary":
        return tuple(Column(n, Kind.TEXT) for n in ("table", "column", "unit", "meaning"))
    raise KeyError(name)


SAMPLE_COLUMNS: Final = (
    (Column("trial_id", Kind.INT, "trials"),)
    + tuple(
        Column(
            SAMPLE_RENAMES.get(n, n),
            Kind.FLOAT if RECORD_DTYPE.fields[n][0].kind == "f" else Kind.INT,  # type: ignore[index]
        )
        for n in RECORD_DTYPE.names or ()
    )
    + (Column("t_since_arm_s", Kind.FLOAT),)
)
"""`samples`: the database trial id, every `controller.wire.RECORD_DTYPE` field, then
`t_since_arm_s` (t_s minus the t_s of the trial's first record: time since it was armed)."""


def lookup_rows(name: str) -> list[tuple[int, str]]:
    """(code, name) rows of a lookup table: the meaning of the integer codes in `samples`."""
    if name == "subtasks":  # raw_label, label, truth
        return [(subtasks.UNKNOWN, "unknown")] + [(i, n) for i, n in enumerate(subtasks.NAMES)]
    if name == "phases":  # phase
        return [(int(p), p.name.lower()) for p in TrialPhase]
    if name == "safety_flags":  # bits of safety_flags
        return [(int(f), (f.name or "").lower()) for f in SafetyFlag if f.value]
    raise KeyError(name)


# ---------------------------------------------------------------------------- reading


class _Scope:
    """Which rows an export holds: everything, or what some sessions refer to."""

    def __init__(self, session_ids: Sequence[int] | None) -> None:
        self.ids = None if session_ids is None else sorted(set(session_ids))

    def where(self, name: str) -> list[ColumnElement[bool]]:
        ids = self.ids
        if ids is None:
            return []
        sessions = StudySession.id.in_(ids)
        trials = select(Trial.id).where(Trial.session_id.in_(ids))
        clauses: dict[str, ColumnElement[bool]] = {
            "sessions": sessions,
            "trials": Trial.session_id.in_(ids),
            "participants": Participant.id.in_(select(StudySession.participant_id).where(sessions)),
            "protocols": Protocol.id.in_(select(StudySession.protocol_id).where(sessions)),
            "labels": Label.trial_id.in_(trials),
            "sample_gaps": SampleGap.trial_id.in_(trials),
            "events": or_(Event.session_id.in_(ids), Event.trial_id.in_(trials)),
            "models": ClassifierModel.id.in_(
                select(Trial.model_id).where(Trial.session_id.in_(ids))
            ),
            "software_versions": or_(
                SoftwareVersion.id.in_(select(StudySession.software_version_id).where(sessions)),
                SoftwareVersion.id.in_(
                    select(Trial.software_version_id).where(Trial.session_id.in_(ids))
                ),
            ),
        }
        return [clauses[name]]


def _query(name: str, scope: _Scope) -> Select[Any]:
    table = SOURCES[name]
    cols: list[Any] = [table.c[c.name] for c in table_columns(name) if c.name in table.c]
    query = select(*cols)
    if name == "trials":
        query = query.add_columns(StudySession.participant_id).join(
            StudySession, StudySession.id == Trial.session_id
        )
    return query.where(*scope.where(name)).order_by(table.c.id)


def _plain(value: Any) -> Any:
    return value.value if isinstance(value, Enum) else value


def _entity_rows(
    db: Session, name: str, scope: _Scope, best_ids: set[int] | None = None
) -> Iterator[tuple[Any, ...]]:
    """Rows of an entity table in file column order (JSON values as Python objects)."""
    names = [c.name for c in table_columns(name)]
    result = db.execute(_query(name, scope).execution_options(yield_per=BATCH_ROWS))
    for row in result:
        values = [_plain(v) for v in row]
        if name == "trials":  # participant_id was selected last; it goes after session_id
            values.insert(names.index("participant_id"), values.pop())
        if name == "labels":
            values.append(values[names.index("id")] in (best_ids or ()))
        yield tuple(values)


def _best_label_ids(db: Session, trial_ids: Sequence[int]) -> set[int]:
    best: set[int] = set()
    for start in range(0, len(trial_ids), 500):
        chosen = best_labels(db, trial_ids[start : start + 500])
        best.update(label.id for by_subtask in chosen.values() for label in by_subtask.values())
    return best


def _begin_snapshot(db: Session) -> None:
    """Read everything that follows from one snapshot of the database (recordings may be
    writing meanwhile). Only possible if `db` has not started a transaction yet."""
    if db.in_transaction():
        return
    dialect = db.get_bind().dialect.name
    if dialect == "postgresql":
        db.connection(
            execution_options={"isolation_level": "REPEATABLE READ", "postgresql_readonly": True}
        )
    elif dialect == "sqlite":
        # pysqlite starts no transaction for reads: without BEGIN each SELECT sees new data.
        db.connection().exec_driver_sql("BEGIN")


def _db_revision(db: Session) -> str | None:
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(db.connection()).get_current_revision()


def _check_sessions(db: Session, session_ids: Sequence[int] | None) -> None:
    if session_ids is None:
        return
    if not session_ids:
        raise InputError("give at least one session id to filter by (or none for everything)")
    found = set(db.scalars(select(StudySession.id).where(StudySession.id.in_(session_ids))))
    missing = sorted(set(session_ids) - found)
    if missing:
        raise InputError(f"no session with id {', '.join(map(str, missing))}")


# ---------------------------------------------------------------------------- writers


def _time_text(value: datetime) -> str:
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S.%fZ")


def _json_text(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), ensure_ascii=False)


class _Sink(ABC):
    """Where tables go. Subclasses write one format."""

    @abstractmethod
    def table(self, name: str, columns: Sequence[Column], rows: Iterable[Sequence[Any]]) -> int: ...

    @abstractmethod
    def samples(self, trial_id: int, records: np.ndarray, t_since_arm_s: np.ndarray) -> int: ...

    @abstractmethod
    def finish(self, manifest: dict[str, Any]) -> None: ...

    @abstractmethod
    def discard(self) -> None: ...


def _batches(rows: Iterable[Sequence[Any]], size: int = BATCH_ROWS) -> Iterator[list[Any]]:
    batch: list[Any] = []
    for row in rows:
        batch.append(row)
        if len(batch) >= size:
            yield batch
            batch = []
    if batch:
        yield batch


class _SqliteSink(_Sink):
    _TYPES: Final = {
        Kind.INT: "INTEGER",
        Kind.FLOAT: "REAL",
        Kind.BOOL: "INTEGER",
        Kind.TEXT: "TEXT",
        Kind.TIME: "TEXT",
        Kind.JSON: "TEXT",
    }

    def __init__(self, path: Path) -> None:
        self.path = path
        self.con = sqlite3.connect(path, isolation_level=None)
        # A scratch file until it is linked into place: no journal, no fsync per statement.
        self.con.execute("PRAGMA journal_mode=OFF")
        self.con.execute("PRAGMA synchronous=OFF")
        self.con.execute("BEGIN")
        self._samples_insert = ""

    def _create(self, name: str, columns: Sequence[Column]) -> None:
        defs = []
        for c in columns:
            d = f'"{c.name}" {self._TYPES[c.kind]}'
            if c.primary_key:
                d += " PRIMARY KEY"
            if c.references:
                d += f' REFERENCES "{c.references}"(id)'
            defs.append(d)
        self.con.execute(f'CREATE TABLE "{name}" ({", ".join(defs)})')

    def table(self, name: str, columns: Sequence[Column], rows: Iterable[Sequence[Any]]) -> int:
        self._create(name, columns)
        convert = [self._converter(c.kind) for c in columns]
        sql = f'INSERT INTO "{name}" VALUES ({", ".join("?" * len(columns))})'
        n = 0
        for batch in _batches(rows):
            self.con.executemany(
                sql, [[f(v) for f, v in zip(convert, row, strict=True)] for row in batch]
            )
            n += len(batch)
        return n

    @staticmethod
    def _converter(kind: Kind) -> Callable[[Any], Any]:
        def keep(v: Any) -> Any:
            return v

        if kind is Kind.BOOL:
            return lambda v: None if v is None else int(bool(v))
        if kind is Kind.TIME:
            return lambda v: None if v is None else _time_text(v)
        if kind is Kind.JSON:
            return lambda v: None if v is None else _json_text(v)
        return keep

    def samples(self, trial_id: int, records: np.ndarray, t_since_arm_s: np.ndarray) -> int:
        if not self._samples_insert:
            self._create("samples", SAMPLE_COLUMNS)
            marks = ", ".join("?" * (len(SAMPLE_COLUMNS) - 1))
            self._samples_insert = f"INSERT INTO samples VALUES ({{trial_id}}, {marks})"
        # The trial id is an int from the database, so formatting it into the SQL is safe.
        rows = [(*r, t) for r, t in zip(records.tolist(), t_since_arm_s.tolist(), strict=True)]
        self.con.executemany(self._samples_insert.format(trial_id=int(trial_id)), rows)
        return len(records)

    def finish(self, manifest: dict[str, Any]) -> None:
        if not self._samples_insert:
            self._create("samples", SAMPLE_COLUMNS)
        for sql in _SQLITE_INDEXES:
            self.con.execute(sql)
        self.table("manifest", table_columns("manifest"), _manifest_rows(manifest))
        self.con.execute("COMMIT")
        self.con.execute("PRAGMA journal_mode=DELETE")  # one plain file, no -wal beside it
        self.con.close()

    def discard(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self.con.close()
        self.path.unlink(missing_ok=True)


_SQLITE_INDEXES: Final = (
    "CREATE INDEX ix_samples_trial_id_seq ON samples (trial_id, seq)",
    "CREATE INDEX ix_sessions_participant_id ON sessions (participant_id)",
    "CREATE INDEX ix_trials_session_id ON trials (session_id, slot, attempt)",
    "CREATE INDEX ix_labels_trial_id ON labels (trial_id, subtask)",
    "CREATE INDEX ix_sample_gaps_trial_id ON sample_gaps (trial_id, first_seq)",
    "CREATE INDEX ix_events_trial_id_seq ON events (trial_id, seq)",
    "CREATE INDEX ix_events_session_id ON events (session_id, wall_time)",
)


def _manifest_rows(manifest: dict[str, Any]) -> list[tuple[str, str]]:
    """The manifest as flat (key, value) text rows: nested keys joined by dots."""
    rows: list[tuple[str, str]] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, str):
            rows.append((prefix, value))
        else:
            rows.append((prefix, _json_text(value)))

    walk("", {k: v for k, v in manifest.items() if k not in ("files", "columns")})
    return rows


class _ArrowSink(_Sink):
    """CSV or Parquet files in a folder, written through Arrow (C++ writers: fast, exact)."""

    def __init__(self, folder: Path, fmt: ExportFormat) -> None:
        import pyarrow as pa

        self.pa = pa
        self.folder = folder
        self.fmt = fmt
        self.suffix = ".csv" if fmt is ExportFormat.CSV else ".parquet"
        self._samples_writer: Any = None
        self._pending: list[Any] = []
        self._pending_rows = 0
        fields = [self._field("samples", c.name, self._sample_type(c.name)) for c in SAMPLE_COLUMNS]
        self.samples_schema = pa.schema(fields)

    def _field(self, table: str, name: str, type_: Any) -> Any:
        """A field; Parquet fields carry the dictionary's unit and meaning as metadata."""
        if self.fmt is ExportFormat.CSV:
            return self.pa.field(name, type_)
        unit, meaning = describe(table, name)
        return self.pa.field(name, type_, metadata={"unit": unit, "meaning": meaning})

    def _sample_type(self, name: str) -> Any:
        pa = self.pa
        if name == "trial_id":
            return pa.int64()
        if name == "t_since_arm_s":
            return pa.float64()
        source = {v: k for k, v in SAMPLE_RENAMES.items()}.get(name, name)
        dtype = RECORD_DTYPE.fields[source][0]  # type: ignore[index]
        if dtype == np.dtype("<u8"):
            return pa.int64()  # seq: below 2**63; signed 64-bit reads everywhere
        return pa.from_numpy_dtype(dtype)

    def _arrow_type(self, kind: Kind) -> Any:
        pa = self.pa
        return {
            Kind.INT: pa.int64(),
            Kind.FLOAT: pa.float64(),
            Kind.BOOL: pa.bool_(),
            Kind.TEXT: pa.string(),
            Kind.TIME: pa.timestamp("us", tz="UTC"),
            Kind.JSON: pa.string(),
        }[kind]

    def _open(self, name: str, schema: Any) -> Any:
        # The dictionary is CSV in both formats: the one file to read first, with any tool.
        as_csv = self.fmt is ExportFormat.CSV or name == "dictionary"
        path = self.folder / (name + (".csv" if as_csv else self.suffix))
        if as_csv:
            import pyarrow.csv as pcsv

            return pcsv.CSVWriter(path, schema)
        import pyarrow.parquet as pq

        return pq.ParquetWriter(path, schema, compression=PARQUET_COMPRESSION)

    def table(self, name: str, columns: Sequence[Column], rows: Iterable[Sequence[Any]]) -> int:
        pa = self.pa
        schema = pa.schema([self._field(name, c.name, self._arrow_type(c.kind)) for c in columns])
        n = 0
        writer = self._open(name, schema)
        try:
            for batch in _batches(rows):
                arrays = []
                for i, c in enumerate(columns):
                    values = [row[i] for row in batch]
                    if c.kind is Kind.JSON:
                        values = [None if v is None else _json_text(v) for v in values]
                    arrays.append(pa.array(values, type=schema.field(i).type))
                writer.write_batch(pa.record_batch(arrays, schema=schema))
                n += len(batch)
            if n == 0 and self.fmt is ExportFormat.PARQUET and name != "dictionary":
                writer.write_table(schema.empty_table())  # a file readers accept, with schema
        finally:
            writer.close()
        return n

    def samples(self, trial_id: int, records: np.ndarray, t_since_arm_s: np.ndarray) -> int:
        pa = self.pa
        if self._samples_writer is None:
            self._samples_writer = self._open("samples", self.samples_schema)
        arrays = [pa.array(np.full(len(records), trial_id, dtype=np.int64))]
        for name in RECORD_DTYPE.names or ():
            column = records[name]
            if column.dtype == np.dtype("<u8"):
                column = column.astype(np.int64)
            arrays.append(pa.array(column))
        arrays.append(pa.array(np.asarray(t_since_arm_s, dtype=np.float64)))
        batch = pa.record_batch(arrays, schema=self.samples_schema)
        if self.fmt is ExportFormat.CSV:
            self._samples_writer.write_batch(batch)
        else:
            self._pending.append(batch)
            self._pending_rows += len(records)
            if self._pending_rows >= PARQUET_ROW_GROUP_ROWS:
                self._flush_row_group()
        return len(records)

    def _flush_row_group(self) -> None:
        if self._pending:
            table = self.pa.Table.from_batches(self._pending, schema=self.samples_schema)
            self._samples_writer.write_table(table, row_group_size=len(table))
        self._pending, self._pending_rows = [], 0

    def finish(self, manifest: dict[str, Any]) -> None:
        if self._samples_writer is None:
            self._samples_writer = self._open("samples", self.samples_schema)
            if self.fmt is ExportFormat.PARQUET:
                self._samples_writer.write_table(self.samples_schema.empty_table())
        self._flush_row_group()
        self._samples_writer.close()
        self._samples_writer = None

    def discard(self) -> None:
        if self._samples_writer is not None:
            with contextlib.suppress(Exception):
                self._samples_writer.close()
        shutil.rmtree(self.folder, ignore_errors=True)


# ---------------------------------------------------------------------------- the export


@dataclass
class ExportResult:
    format: ExportFormat
    path: Path
    """The SQLite file, or the CSV/Parquet folder."""
    manifest_path: Path
    manifest: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    """Every file written, the manifest last."""

    @property
    def n_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.files)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(CHUNK_BYTES):
            digest.update(block)
    return digest.hexdigest()


def sidecar_path(path: Path) -> Path:
    """Where the manifest of a SQLite export goes: `PATH.manifest.json`."""
    return path.with_name(path.name + ".manifest.json")


def _check_target(fmt: ExportFormat, out: Path) -> None:
    if fmt is ExportFormat.SQLITE:
        for p in (out, sidecar_path(out)):
            if p.exists() or p.is_symlink():
                raise InputError(f"{p} exists: an export never overwrites a file")
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out} exists and is not an empty folder: an export never overwrites")


def _link_into_place(tmp: Path, final: Path) -> None:
    """Give `tmp` the name `final`, failing (never replacing) if `final` appeared meanwhile."""
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise InputError(f"{final} appeared during the export: not overwritten") from None
    except OSError:  # no hard links on this file system: check, then rename
        if final.exists():
            raise InputError(f"{final} appeared during the export: not overwritten") from None
        os.rename(tmp, final)
        return
    tmp.unlink()


def export_database(
    db: Session,
    fmt: ExportFormat | str,
    out: str | Path,
    *,
    session_ids: Sequence[int] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExportResult:
    """Write the database (or what sessions `session_ids` refer to) to `out` in format `fmt`.

    sqlite: `out` is the file to create (its manifest goes to `out.manifest.json` too);
    csv, parquet: `out` is a folder to create (or an empty one). `progress(done, total)` is
    called after each trial's samples. Raises InputError for an unknown format or session,
    or when `out` exists. Reads `db` in one snapshot; call it on a fresh session.
    """
    fmt = parse_format(fmt)
    out = Path(out).expanduser()
    _check_target(fmt, out)
    _begin_snapshot(db)
    _check_sessions(db, session_ids)
    out.parent.mkdir(parents=True, exist_ok=True)

    sink: _Sink
    if fmt is ExportFormat.SQLITE:
        work = out.with_name(f".{out.name}.{uuid.uuid4().hex[:12]}.part")
        sink = _SqliteSink(work)
    else:
        work = out.with_name(f".{out.name}.{uuid.uuid4().hex[:12]}.part")
        work.mkdir()  # not mkdtemp: the folder gets the usual permissions (umask)
        sink = _ArrowSink(work, fmt)
    try:
        manifest = _write_all(db, sink, fmt, _Scope(session_ids), progress)
        return _place(fmt, work, out, manifest)
    except BaseException:
        sink.discard()
        raise


def _in_session_order(results: list[Any]) -> list[Any]:
    """Superseded attempts marked, rows by session, slot and attempt (as phrilab analyze)."""
    mark_superseded(results)
    return sorted(results, key=lambda r: (r.row["session"], r.row["slot"], r.row["attempt"]))


def _trial_inputs(db: Session) -> tuple[dict[int, Any], dict[int, Any]]:
    """Every trial's TrialMeta and best onset labels (analysis.studysource), by trial id."""
    from analysis.studysource import best_onsets, database_tables, trial_metas

    tables = database_tables(db)
    return trial_metas(tables), best_onsets(tables["labels"])


def _write_all(
    db: Session,
    sink: _Sink,
    fmt: ExportFormat,
    scope: _Scope,
    progress: Callable[[int, int], None] | None,
) -> dict[str, Any]:
    created = datetime.now(UTC)
    counts: dict[str, int] = {}
    trial_ids = list(db.scalars(select(Trial.id).where(*scope.where("trials")).order_by(Trial.id)))
    best = _best_label_ids(db, trial_ids)
    for name in SOURCES:
        counts[name] = sink.table(name, table_columns(name), _entity_rows(db, name, scope, best))
    for name in LOOKUP_TABLES:
        counts[name] = sink.table(name, table_columns(name), lookup_rows(name))
    counts["samples"] = 0
    metas, onsets = _trial_inputs(db)
    results = []
    for i, trial_id in enumerate(trial_ids, start=1):
        parts: list[np.ndarray] = []
        for records in iter_samples(db, trial_id):
            t0 = parts[0]["t_s"][0] if parts else records["t_s"][0]
            counts["samples"] += sink.samples(trial_id, records, records["t_s"] - t0)
            parts.append(records)
        whole = np.concatenate(parts) if parts else None
        result = evaluate_trial(metas[trial_id], whole, onsets.get(trial_id))
        result.records = result.signals = None  # keep the row only: memory stays per trial
        results.append(result)
        if progress is not None:
            progress(i, len(trial_ids))
    counts["trial_table"] = sink.table(
        "trial_table",
        table_columns("trial_table"),
        ([r.row[c.name] for c in TRIAL_COLUMNS] for r in _in_session_order(results)),
    )
    columns = {
        name: [c.name for c in table_columns(name)]
        for name in (*SOURCES, *LOOKUP_TABLES, "samples", *DERIVED_TABLES)
    }
    if fmt is ExportFormat.SQLITE:
        columns["manifest"] = [c.name for c in table_columns("manifest")]
    described = dictionary_rows(columns)
    counts["dictionary"] = sink.table("dictionary", table_columns("dictionary"), described)
    manifest: dict[str, Any] = {
        "format": "phrilab-export",
        "format_version": FORMAT_VERSION,
        "export_format": fmt.value,
        "created_utc": _time_text(created),
        "software_version": __version__,
        "schema": {"db_revision": _db_revision(db), "wire_schema_version": SCHEMA_VERSION},
        "database": db.get_bind().dialect.name,
        "sessions": scope.ids,
        "counts": counts,
        "columns": columns,
    }
    sink.finish(manifest)
    return manifest


def _place(fmt: ExportFormat, work: Path, out: Path, manifest: dict[str, Any]) -> ExportResult:
    if fmt is ExportFormat.SQLITE:
        manifest["files"] = {out.name: {"sha256": sha256_file(work), "bytes": work.stat().st_size}}
        side = sidecar_path(out)
        side_work = side.with_name(f".{side.name}.{uuid.uuid4().hex[:12]}.part")
        side_work.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        try:
            _link_into_place(work, out)
            try:
                _link_into_place(side_work, side)
            except BaseException:
                out.unlink()
                raise
        finally:
            side_work.unlink(missing_ok=True)
        return ExportResult(fmt, out, side, manifest, [out, side])

    names = sorted(p.name for p in work.iterdir())
    manifest["files"] = {
        n: {"sha256": sha256_file(work / n), "bytes": (work / n).stat().st_size} for n in names
    }
    (work / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    if out.exists():
        out.rmdir()  # empty (checked): replaced by the finished folder
    try:
        os.rename(work, out)
    except OSError:
        raise InputError(f"{out} appeared during the export: not overwritten") from None
    files = [out / n for n in names] + [out / MANIFEST_NAME]
    return ExportResult(fmt, out, out / MANIFEST_NAME, manifest, files)


MANIFEST_NAME: Final = "manifest.json"


# ---------------------------------------------------------------------------- streaming


@dataclass
class ExportStream:
    """An export built in a scratch folder, read out in pieces (then the folder goes)."""

    filename: str
    media_type: str
    result: ExportResult
    scratch: Path
    size: int | None  # bytes, when known in advance (the SQLite file)
    sha256: str | None  # of the streamed bytes, when known in advance
    chunk_bytes: int = CHUNK_BYTES

    def __iter__(self) -> Iterator[bytes]:
        try:
            if self.result.format is ExportFormat.SQLITE:
                with self.result.path.open("rb") as f:
                    while block := f.read(self.chunk_bytes):
                        yield block
            else:
                yield from _zip_stream(self.result, self.chunk_bytes)
        finally:
            self.close()

    def close(self) -> None:
        """Remove the scratch folder (safe to call more than once)."""
        shutil.rmtree(self.scratch, ignore_errors=True)


def stream_export(
    db: Session,
    fmt: ExportFormat | str,
    *,
    session_ids: Sequence[int] | None = None,
    work_dir: str | Path | None = None,
    chunk_bytes: int = CHUNK_BYTES,
) -> ExportStream:
    """Build an export in a scratch folder under `work_dir` (default: the system's temporary
    folder), for streaming: the SQLite file as is, CSV and Parquet folders as a zip written
    on the fly. Iterate the result to get the bytes; the scratch folder is removed when the
    iteration ends (or on `close()`). Raises InputError like `export_database`."""
    fmt = parse_format(fmt)
    if work_dir is not None:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="phrilab-export-", dir=work_dir))
    stem = "phrilab-export-" + datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    try:
        if fmt is ExportFormat.SQLITE:
            result = export_database(db, fmt, scratch / f"{stem}.sqlite", session_ids=session_ids)
            return ExportStream(
                result.path.name,
                "application/vnd.sqlite3",
                result,
                scratch,
                result.path.stat().st_size,
                result.manifest["files"][result.path.name]["sha256"],
                chunk_bytes,
            )
        result = export_database(db, fmt, scratch / f"{stem}-{fmt}", session_ids=session_ids)
        return ExportStream(
            f"{result.path.name}.zip", "application/zip", result, scratch, None, None, chunk_bytes
        )
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise


class _Pipe(io.RawIOBase):
    """A write-only, unseekable byte sink the zip writer fills and the stream empties."""

    def __init__(self) -> None:
        self.buffer = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        self.buffer += data
        return len(data)

    def take(self) -> bytes:
        data = bytes(self.buffer)
        self.buffer.clear()
        return data


def _zip_stream(result: ExportResult, chunk_bytes: int) -> Iterator[bytes]:
    """The export folder as a zip (members under the folder's name), produced piece by piece:
    zipfile writes data descriptors when its file cannot seek, so nothing is held back."""
    pipe = _Pipe()
    folder = result.path
    # CSV text deflates ~5x; Parquet is already compressed, so it is stored as is.
    compression = zipfile.ZIP_DEFLATED if result.format is ExportFormat.CSV else zipfile.ZIP_STORED
    with zipfile.ZipFile(pipe, "w", compression=compression, compresslevel=1) as archive:
        for path in [result.manifest_path] + [p for p in result.files if p != result.manifest_path]:
            info = zipfile.ZipInfo.from_file(path, arcname=f"{folder.name}/{path.name}")
            info.compress_type = compression
            setattr(info, "_compresslevel", 1)  # noqa: B010 (zipfile reads the private name)
            size = path.stat().st_size
            with path.open("rb") as src, archive.open(info, "w", force_zip64=size > 1 << 31) as dst:
                while block := src.read(chunk_bytes):
                    dst.write(block)
                    if len(pipe.buffer) >= chunk_bytes:
                        yield pipe.take()
    yield pipe.take()
