"""The trial file: one trial's every cycle and its metadata, in one self-describing file.

Used for simulated trials, for the controller's durable trial log, and by the export. Layout
(all little-endian):

    offset 0   b"PHTRIAL\\0"                  magic (8 bytes)
           8   uint32 format version (1)
          12   uint32 header length H
          16   header: UTF-8 JSON, padded with spaces so records start at a multiple of 64
           D   records: controller.wire.RECORD_DTYPE, back to back (D = data offset)
               [trailer: UTF-8 JSON, uint64 its length, b"PHTREND\\0"]   when finished

The header holds the schema version, the record layout (names, types, offsets), the rate and
the trial's metadata (condition, participant, seed, software version, ...). A file without a
trailer is a log whose trial had not finished (or whose writer crashed): every whole record
is still readable; a partial last record is dropped and reported. Files are never
overwritten: writers create them exclusively.

    import numpy as np
    from controller.trialfile import read_trial
    trial = read_trial("P01-01-C2.phtrial")
    trial.records["f_h_n"], trial.metadata["condition"]["name"]
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from controller import __version__
from controller.errors import InputError
from controller.wire import RECORD_DTYPE, SCHEMA_VERSION, layout

MAGIC = b"PHTRIAL\0"
END_MAGIC = b"PHTREND\0"
FORMAT_VERSION = 1
SUFFIX = ".phtrial"
_ALIGN = 64


@dataclass
class TrialFile:
    """A trial read from disk."""

    path: Path
    records: np.ndarray  # RECORD_DTYPE, one per cycle
    metadata: dict[str, Any]
    rate_hz: float
    trailer: dict[str, Any] = field(default_factory=dict)  # empty if unfinished
    dropped_bytes: int = 0  # partial record at the end of an unfinished log

    @property
    def finished(self) -> bool:
        return bool(self.trailer)

    @property
    def events(self) -> list[dict[str, Any]]:
        return list(self.trailer.get("events", []))


def _header_bytes(metadata: dict[str, Any], rate_hz: float) -> bytes:
    header = {
        "format": "phrilab-trial",
        "schema_version": SCHEMA_VERSION,
        "software_version": __version__,
        "rate_hz": rate_hz,
        "record_size": RECORD_DTYPE.itemsize,
        "record_layout": layout(RECORD_DTYPE),
        "metadata": metadata,
    }
    body = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    pad = (-(16 + len(body))) % _ALIGN
    body += b" " * pad
    return MAGIC + struct.pack("<II", FORMAT_VERSION, len(body)) + body


def _trailer_bytes(trailer: dict[str, Any]) -> bytes:
    body = json.dumps(trailer, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return body + struct.pack("<Q", len(body)) + END_MAGIC


class TrialWriter:
    """Appends records to a new trial file (the durable log); `finish` writes the trailer.

    The file is created exclusively (never overwrites). `flush` hands the data to the OS and
    fsyncs it, so a crash of this process loses nothing flushed.
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any], rate_hz: float) -> None:
        self.path = Path(path)
        # kept open; participant data: the owner's only, whatever the umask
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        self._f: IO[bytes] | None = os.fdopen(fd, "wb")
        self._f.write(_header_bytes(metadata, rate_hz))
        self.records = 0
        self.flush()

    def append(self, records: np.ndarray) -> None:
        if self._f is None:
            raise ValueError(f"trial file {self.path} is already finished")
        if records.dtype != RECORD_DTYPE:
            raise ValueError("records must have controller.wire.RECORD_DTYPE")
        self._f.write(np.ascontiguousarray(records).tobytes())
        self.records += len(records)

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())

    def finish(self, trailer: dict[str, Any]) -> None:
        if self._f is None:
            return
        self._f.write(_trailer_bytes({"records": self.records, **trailer}))
        self.flush()
        self._f.close()
        self._f = None

    def close(self) -> None:
        """Close without a trailer (the file stays a readable, unfinished log)."""
        if self._f is not None:
            self.flush()
            self._f.close()
            self._f = None


def write_trial(
    path: str | Path,
    records: np.ndarray,
    metadata: dict[str, Any],
    rate_hz: float,
    trailer: dict[str, Any] | None = None,
) -> Path:
    """Write a whole trial atomically: a temporary file linked into place, never overwriting."""
    final = Path(path)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.part")
    writer = TrialWriter(tmp, metadata, rate_hz)
    try:
        writer.append(records)
        writer.finish(trailer or {})
        os.link(tmp, final)  # fails if `final` exists
    finally:
        writer.close()
        tmp.unlink(missing_ok=True)
    return final


def read_trial(path: str | Path) -> TrialFile:
    """Read a trial file; InputError with a one-line reason for anything else."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read trial file {p}: {exc.strerror or exc}") from None
    if len(data) < 16 or data[:8] != MAGIC:
        raise InputError(f"{p}: not a phrilab trial file (bad magic)")
    version, hlen = struct.unpack_from("<II", data, 8)
    if version != FORMAT_VERSION:
        raise InputError(f"{p}: trial format {version}, this phrilab reads {FORMAT_VERSION}")
    if 16 + hlen > len(data):
        raise InputError(f"{p}: truncated header")
    try:
        header = json.loads(data[16 : 16 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(f"{p}: corrupt header") from None
    if header.get("schema_version") != SCHEMA_VERSION:
        raise InputError(
            f"{p}: record schema version {header.get('schema_version')}, "
            f"this phrilab reads {SCHEMA_VERSION}"
        )
    if [tuple(x) for x in header.get("record_layout", [])] != layout(RECORD_DTYPE):
        raise InputError(f"{p}: record layout differs from this phrilab's")
    start = 16 + hlen
    end = len(data)
    trailer: dict[str, Any] = {}
    if end - start >= 16 and data[-8:] == END_MAGIC:
        (tlen,) = struct.unpack_from("<Q", data, end - 16)
        t0 = end - 16 - tlen
        if t0 < start:
            raise InputError(f"{p}: corrupt trailer")
        try:
            trailer = json.loads(data[t0 : end - 16].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise InputError(f"{p}: corrupt trailer") from None
        end = t0
    size = RECORD_DTYPE.itemsize
    n = (end - start) // size
    dropped = (end - start) - n * size
    if trailer and dropped:
        raise InputError(f"{p}: record block is not a whole number of records")
    records = np.frombuffer(data, dtype=RECORD_DTYPE, count=n, offset=start).copy()
    return TrialFile(
        path=p,
        records=records,
        metadata=header.get("metadata", {}),
        rate_hz=float(header.get("rate_hz", 0.0)),
        trailer=trailer,
        dropped_bytes=dropped,
    )
