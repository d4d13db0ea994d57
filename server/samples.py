"""Loop records of a trial, stored as chunks: blobs of raw `RECORD_DTYPE` records.

    append_samples(session, trial.id, records)   # as the recorder drains the stream
    records = load_samples(session, trial.id)    # every stored record, in seq order
    missing = sample_gaps(session, trial.id)     # seq ranges that were not recorded

One row per chunk instead of one per cycle keeps a 144-trial study small and fast to write
and read (numbers in docs/database.md). A chunk blob is self-describing:

    header (16 bytes, little-endian): magic b"PHSC", u2 wire schema version, u1 codec,
    u1 reserved (0), u4 record size in bytes, u4 record count
    payload: codec 0: the records' bytes; codec 1: those bytes zlib-compressed;
             codec 2 (default): those bytes byte-shuffled, then zlib-compressed

Byte-shuffling (as blosc does) writes byte k of every record, then byte k+1, ...: the slowly
changing high bytes of each field line up, so zlib finds far more to remove (2.4x instead of
1.7x on realistic records, and faster, both measured).

Samples are append-only: a record whose seq is not after every stored one is refused, never
overwritten. Jumps in seq are recorded as gaps, and so are ranges the recorder reports lost.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Final

import numpy as np
from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session

from controller.errors import InputError
from controller.wire import RECORD_DTYPE, SCHEMA_VERSION
from server.models import SampleChunk, SampleGap, Trial


class Codec(IntEnum):
    RAW = 0  # the records' bytes
    ZLIB = 1  # zlib level 1 of the records' bytes
    SHUFFLE_ZLIB = 2  # zlib level 1 of the byte-shuffled records' bytes


MAGIC: Final = b"PHSC"
HEADER: Final = struct.Struct("<4sHBBII")
ZLIB_LEVEL: Final = 1
"""zlib level 1: nearly level 6's size at about twice its speed (measured)."""
DEFAULT_CODEC: Final = Codec.SHUFFLE_ZLIB
MAX_CHUNK_RECORDS: Final = 1000
"""Largest chunk, records (2 s at 500 Hz, 144 kB raw); longer appends are split."""


def encode_chunk(records: np.ndarray, codec: Codec = DEFAULT_CODEC) -> bytes:
    """Header plus the records' little-endian bytes, compressed by `codec`.

    `records`: 1-D array of `controller.wire.RECORD_DTYPE`. Raises InputError otherwise.
    """
    records = _checked_records(records)
    if codec is Codec.RAW:
        payload = records.tobytes()
    elif codec is Codec.ZLIB:
        payload = zlib.compress(records.tobytes(), ZLIB_LEVEL)
    elif codec is Codec.SHUFFLE_ZLIB:
        planes = records.view(np.uint8).reshape(len(records), RECORD_DTYPE.itemsize).T
        payload = zlib.compress(planes.tobytes(), ZLIB_LEVEL)
    else:
        raise InputError(f"unknown sample codec {codec!r}")
    header = HEADER.pack(MAGIC, SCHEMA_VERSION, int(codec), 0, RECORD_DTYPE.itemsize, len(records))
    return header + payload


def decode_chunk(data: bytes) -> np.ndarray:
    """The records of one chunk blob (an array of `RECORD_DTYPE`; read-only for codecs 0, 1).

    Raises InputError if the blob is not a chunk, was written with another record layout, or
    is truncated.
    """
    if len(data) < HEADER.size:
        raise InputError(f"sample chunk too short ({len(data)} bytes) for its header")
    magic, schema, codec, _reserved, itemsize, n_records = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise InputError(f"not a sample chunk (magic {magic!r})")
    if schema != SCHEMA_VERSION or itemsize != RECORD_DTYPE.itemsize:
        raise InputError(
            f"sample chunk written with wire schema {schema} ({itemsize}-byte records); "
            f"this phrilab reads schema {SCHEMA_VERSION} ({RECORD_DTYPE.itemsize}-byte records)"
        )
    if codec not in tuple(Codec):
        raise InputError(f"sample chunk has unknown codec {codec}")
    payload = memoryview(data)[HEADER.size :]
    raw: bytes | memoryview = payload
    if codec != Codec.RAW:
        try:
            raw = zlib.decompress(payload)
        except zlib.error as exc:
            raise InputError(f"sample chunk payload is corrupt: {exc}") from None
    if len(raw) != n_records * itemsize:
        raise InputError(
            f"sample chunk holds {len(raw)} bytes, its header promises {n_records} records"
        )
    if codec == Codec.SHUFFLE_ZLIB:
        planes = np.frombuffer(raw, dtype=np.uint8).reshape(itemsize, n_records)
        return np.ascontiguousarray(planes.T).view(RECORD_DTYPE).reshape(n_records)
    return np.frombuffer(raw, dtype=RECORD_DTYPE)


@dataclass(frozen=True)
class AppendResult:
    n_records: int
    n_chunks: int
    gaps: list[tuple[int, int]] = field(default_factory=list)
    """Seq ranges (first, last, inclusive) found missing by this append."""


def append_samples(
    session: Session,
    trial_id: int,
    records: np.ndarray,
    *,
    codec: Codec = DEFAULT_CODEC,
    max_chunk_records: int = MAX_CHUNK_RECORDS,
) -> AppendResult:
    """Store `records` (seq strictly increasing, all after the trial's stored ones) as new
    chunks, record jumps in seq as gaps, and update the trial's sample and gap counts.

    Adds to `session`'s transaction; the caller commits. Raises InputError for bad records,
    an unknown trial or records that would overwrite stored ones.
    """
    records = _checked_records(records)
    if max_chunk_records < 1:
        raise InputError(f"max_chunk_records must be positive, not {max_chunk_records}")
    if len(records) == 0:
        return AppendResult(0, 0)
    seq = records["seq"]
    if not np.all(seq[1:] > seq[:-1]):
        raise InputError("records must have strictly increasing seq")
    first = int(seq[0])

    tail = session.execute(
        select(SampleChunk.chunk_index, SampleChunk.last_seq)
        .where(SampleChunk.trial_id == trial_id)
        .order_by(SampleChunk.chunk_index.desc())
        .limit(1)
    ).first()
    next_index = 0 if tail is None else tail.chunk_index + 1
    stored_last = None if tail is None else int(tail.last_seq)
    if stored_last is not None and first <= stored_last:
        raise InputError(
            f"trial {trial_id}: records from seq {first} overlap stored samples "
            f"(up to seq {stored_last}); samples are never overwritten"
        )
    covered_to = stored_last
    gap_end = session.scalar(
        select(func.max(SampleGap.last_seq)).where(SampleGap.trial_id == trial_id)
    )
    if gap_end is not None and (covered_to is None or gap_end > covered_to):
        if first <= gap_end:
            raise InputError(
                f"trial {trial_id}: records from seq {first} fall inside a recorded gap "
                f"(up to seq {gap_end})"
            )
        covered_to = int(gap_end)

    gaps = []
    if covered_to is not None and first > covered_to + 1:
        gaps.append((covered_to + 1, first - 1))
    jumps = np.flatnonzero(seq[1:] - seq[:-1] > 1)
    gaps += [(int(seq[i]) + 1, int(seq[i + 1]) - 1) for i in jumps]

    counted = session.execute(
        update(Trial)
        .where(Trial.id == trial_id)
        .values(n_samples=Trial.n_samples + len(records), n_gaps=Trial.n_gaps + len(gaps))
        .execution_options(synchronize_session=False)
    )
    if counted.rowcount != 1:  # type: ignore[attr-defined]
        raise InputError(f"no trial with id {trial_id}")

    chunks = []
    for i, start in enumerate(range(0, len(records), max_chunk_records)):
        part = records[start : start + max_chunk_records]
        chunks.append(
            {
                "trial_id": trial_id,
                "chunk_index": next_index + i,
                "first_seq": int(part["seq"][0]),
                "last_seq": int(part["seq"][-1]),
                "n_records": len(part),
                "data": encode_chunk(part, codec),
            }
        )
    session.execute(insert(SampleChunk), chunks)
    if gaps:
        reason = "not recorded (seq jump)"
        session.execute(
            insert(SampleGap),
            [
                {"trial_id": trial_id, "first_seq": a, "last_seq": b, "reason": reason}
                for a, b in gaps
            ],
        )
    _expire_counts(session, trial_id)
    return AppendResult(len(records), len(chunks), gaps)


def record_gap(
    session: Session, trial_id: int, first_seq: int, last_seq: int, reason: str
) -> SampleGap:
    """Record that loop cycles first_seq..last_seq (inclusive) of a trial were lost (e.g. the
    stream overflowed, or the trial's tail never arrived). The range must not overlap stored
    chunks or other gaps. Adds to `session`'s transaction."""
    if not 0 <= first_seq <= last_seq:
        raise InputError(f"gap seq range {first_seq}..{last_seq} is not a range")
    if not reason.strip():
        raise InputError("a gap needs a reason")
    for model in (SampleChunk, SampleGap):
        clash = session.scalar(
            select(func.count()).where(
                model.trial_id == trial_id,
                model.first_seq <= last_seq,
                model.last_seq >= first_seq,
            )
        )
        if clash:
            what = "stored samples" if model is SampleChunk else "a recorded gap"
            raise InputError(f"trial {trial_id}: gap {first_seq}..{last_seq} overlaps {what}")
    counted = session.execute(
        update(Trial)
        .where(Trial.id == trial_id)
        .values(n_gaps=Trial.n_gaps + 1)
        .execution_options(synchronize_session=False)
    )
    if counted.rowcount != 1:  # type: ignore[attr-defined]
        raise InputError(f"no trial with id {trial_id}")
    gap = SampleGap(trial_id=trial_id, first_seq=first_seq, last_seq=last_seq, reason=reason)
    session.add(gap)
    session.flush()
    _expire_counts(session, trial_id)
    return gap


def sample_gaps(session: Session, trial_id: int) -> list[SampleGap]:
    """The trial's gaps, in seq order."""
    return list(
        session.scalars(
            select(SampleGap).where(SampleGap.trial_id == trial_id).order_by(SampleGap.first_seq)
        )
    )


def iter_samples(session: Session, trial_id: int, batch_chunks: int = 64) -> Iterator[np.ndarray]:
    """The trial's records chunk by chunk, in seq order, without holding them all (export)."""
    query = (
        select(SampleChunk.data)
        .where(SampleChunk.trial_id == trial_id)
        .order_by(SampleChunk.chunk_index)
        .execution_options(yield_per=batch_chunks)
    )
    result = session.scalars(query)
    try:
        for data in result:
            yield decode_chunk(data)
    finally:  # a bad chunk, or a reader that stops early: the server-side cursor closes now
        result.close()


def load_samples(session: Session, trial_id: int) -> np.ndarray:
    """Every stored record of the trial, in seq order (a new writable array; empty if none)."""
    parts = list(iter_samples(session, trial_id))
    if not parts:
        return np.zeros(0, dtype=RECORD_DTYPE)
    return np.concatenate(parts)


def _checked_records(records: np.ndarray) -> np.ndarray:
    if not isinstance(records, np.ndarray) or records.dtype != RECORD_DTYPE:
        got = getattr(records, "dtype", type(records).__name__)
        raise InputError(f"samples must be an array of controller.wire.RECORD_DTYPE, not {got}")
    if records.ndim != 1:
        raise InputError(f"samples must be a 1-D array, not shape {records.shape}")
    return np.ascontiguousarray(records)


def _expire_counts(session: Session, trial_id: int) -> None:
    # The counts were changed by an UPDATE statement; a loaded Trial must re-read them.
    trial = session.identity_map.get(session.identity_key(Trial, trial_id))
    if trial is not None:
        session.expire(trial, ["n_samples", "n_gaps"])
