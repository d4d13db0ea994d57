"""The shared-memory stream from the controller process to everything else.

One writer (the controller) and any number of readers (the server's recorder, the live view,
benchmarks) share one segment `/dev/shm/<name>`, mapped with `mmap` (readers read-only):

- a header: magic, segment format version, `wire.SCHEMA_VERSION`, the record and event layouts,
  sizes and capacities, the writer's pid, and a hot block the writer updates on every write
  (write positions, heartbeat counter and CLOCK_MONOTONIC timestamp);
- a status block: one small JSON document behind a seqlock, written a few times per second;
- a ring of `wire.RECORD_DTYPE` records (one per loop cycle) and a ring of `wire.EVENT_DTYPE`
  events. Each slot is [head stamp u64][payload][tail stamp u64]; a slot holding ring
  position n carries n + 1 in both stamps.

The writer never waits on a reader. A reader copies tail stamps, then payloads, then head
stamps, and keeps a record only if both stamps are n + 1: a tail that moved on means the writer
lapped the reader (counted as `lost`), a head that moved on means the slot was overwritten
while it was being copied (counted as `torn`). This relies on the writer's stores and the
reader's loads each staying in program order, which x86-64 (TSO) guarantees; writers and
readers refuse to start on any other CPU (StreamPlatformError). See docs/stream.md.

    writer = StreamWriter(stream_name(data_dir))          # controller
    writer.write(record)                                   # every cycle, ~1 us
    reader = StreamReader(stream_name(data_dir), start="oldest")   # server
    chunk = reader.read()                                  # chunk.records, chunk.lost, chunk.torn
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import mmap
import os
import platform
import struct
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Literal, NamedTuple, TypeAlias

import numpy as np

from controller.errors import InputError, PhrilabError
from controller.wire import EVENT_DTYPE, RECORD_DTYPE, SCHEMA_VERSION, layout

SHM_DIR: Final = Path("/dev/shm")
MAGIC: Final = b"PHRISTRM"
FORMAT_VERSION: Final = 1
"""Version of the segment format defined in this module (header, status block, slots)."""

DEFAULT_CAPACITY: Final = 65536
"""Records in the ring: 65.5 s at 1 kHz."""
DEFAULT_EVENT_CAPACITY: Final = 4096
DEFAULT_STATUS_BYTES: Final = 16384
"""Size of the status block, its 16-byte seqlock header included."""
DEFAULT_HEARTBEAT_TIMEOUT_S: Final = 0.5

_PAGE: Final = 4096
_STAMP: Final = 8  # bytes of one slot stamp (u64)

# Static header at offset 0, written once before the segment gets its name.
_STATIC: Final = struct.Struct("<8sIIqQQQQQQQQQQQQQQ")
_STATIC_FIELDS: Final = (
    "magic format_version schema_version writer_pid writer_start_ns total_bytes "
    "layout_offset layout_bytes status_offset status_bytes "
    "rec_offset rec_size rec_slot rec_capacity ev_offset ev_size ev_slot ev_capacity"
).split()
# Hot block at byte 256, its own cache lines: u64 words the writer updates while running.
# Every published u64 (these, slot stamps, the status seqlock) is stored and loaded as one
# element of an aligned numpy uint64 view: a single 8-byte access. Never struct.pack_into:
# it zero-fills its target before writing, so a reader could see 0 in between.
_HOT_OFFSET: Final = 256
_REC_WRITE: Final = 0  # records published (the next record's position), byte 256
_HEARTBEAT: Final = 1  # writes and beats, byte 264
_HEARTBEAT_NS: Final = 2  # CLOCK_MONOTONIC of the last write or beat, ns, byte 272
_EV_WRITE: Final = 3  # events published, byte 280
_STATE: Final = 4  # WriterState, byte 288
_HOT_WORDS: Final = 5
_LAYOUT_OFFSET: Final = 512
_STATUS_HEADER: Final = 16  # status block: seq u64, length u64, then the JSON bytes

Start: TypeAlias = Literal["newest", "oldest"] | int
"""Where a reader starts: the newest record already written, the oldest still in the ring, or a
ring position."""


class StreamError(PhrilabError):
    """The stream segment is missing, busy, of another layout, or was used wrongly."""


class StreamNotFoundError(StreamError):
    """No segment of that name exists (no controller has created it)."""


class StreamBusyError(StreamError):
    """Another live writer owns the segment."""


class StreamLayoutError(StreamError):
    """The segment's format, schema version or record layout is not this process's."""


class StreamPlatformError(StreamError):
    """The machine's memory ordering is not known to keep the ring's protocol safe."""


TSO_MACHINES: Final = frozenset({"x86_64", "amd64", "AMD64"})
"""`platform.machine()` names of x86-64 CPUs: total store order and single 8-byte stores,
which the ring's lock-free protocol relies on (docs/stream.md)."""


def check_platform() -> None:
    """StreamPlatformError unless this CPU keeps stores and loads in program order (x86-64):
    on a weakly ordered CPU (aarch64, ...) the ring would need barriers it does not have."""
    machine = platform.machine()
    if machine not in TSO_MACHINES:
        raise StreamPlatformError(
            f"the shared-memory stream needs x86-64 memory ordering (TSO); this machine is "
            f"{machine or 'unknown'}, where readers could see torn records (docs/stream.md)"
        )


class WriterState(IntEnum):
    """The writer's state as the header records it."""

    OPEN = 1  # a writer created it; whether it still lives is what the heartbeat tells
    CLOSED = 2  # the writer closed it cleanly (and unlinked it)
    REPLACED = 3  # a new writer found it stale and put a new segment under its name


class Heartbeat(NamedTuple):
    beats: int  # writes and beats since the segment was created
    t_ns: int  # CLOCK_MONOTONIC (time.monotonic_ns) of the last one, ns


@dataclass(frozen=True, slots=True)
class Chunk:
    """What one read delivered: the records in write order, and what it had to skip."""

    records: np.ndarray  # a copy, the ring's dtype, in write order
    lost: int  # records overwritten before this read could copy them (the writer lapped it)
    torn: int  # records overwritten while being copied, discarded

    def __len__(self) -> int:
        return len(self.records)


@dataclass(frozen=True, slots=True)
class SegmentHeader:
    """The static header of a segment (byte offsets in docs/stream.md)."""

    magic: bytes
    format_version: int
    schema_version: int
    writer_pid: int
    writer_start_ns: int
    total_bytes: int
    layout_offset: int
    layout_bytes: int
    status_offset: int
    status_bytes: int
    rec_offset: int
    rec_size: int
    rec_slot: int
    rec_capacity: int
    ev_offset: int
    ev_size: int
    ev_slot: int
    ev_capacity: int
    record_layout: list[tuple[str, str, int]]
    event_layout: list[tuple[str, str, int]]


def stream_name(data_dir: str | os.PathLike[str]) -> str:
    """Segment name for a data directory: controller and server of one station find the same.

    The name hashes the resolved absolute path, so `data`, `./data` and a symlink to it agree.
    """
    resolved = str(Path(data_dir).expanduser().resolve())
    return "phrilab-" + hashlib.sha256(resolved.encode("utf-8")).hexdigest()[:16]


def segment_path(name: str) -> Path:
    """Where a segment of that name lives (`/dev/shm/<name>`)."""
    if not name or "/" in name or name.startswith(".") or len(name) > 200:
        raise InputError(f"bad stream segment name {name!r} (a plain file name is expected)")
    return SHM_DIR / name


def slot_dtype(dtype: np.dtype) -> np.dtype:
    """One ring slot: head stamp, payload padded to 8 bytes, tail stamp."""
    payload = -(-dtype.itemsize // _STAMP) * _STAMP
    return np.dtype(
        {
            "names": ["head", "rec", "tail"],
            "formats": ["<u8", dtype, "<u8"],
            "offsets": [0, _STAMP, _STAMP + payload],
            "itemsize": 2 * _STAMP + payload,
        }
    )


def _round_up(n: int, to: int = _PAGE) -> int:
    return -(-n // to) * to


def _layout_json(dtype: np.dtype, event_dtype: np.dtype) -> bytes:
    doc = {"record": layout(dtype), "event": layout(event_dtype)}
    return json.dumps(doc, separators=(",", ":")).encode("utf-8")


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by another user
    return True


def _parse_header(buf: Any, name: str) -> SegmentHeader:
    """Header of a mapped segment; raises StreamLayoutError when it is not one of ours."""
    if len(buf) < _LAYOUT_OFFSET or bytes(buf[:8]) != MAGIC:
        raise StreamLayoutError(f"{name} is not a phrilab stream segment (bad magic)")
    values = dict(zip(_STATIC_FIELDS, _STATIC.unpack_from(buf, 0), strict=True))
    if values["format_version"] != FORMAT_VERSION:
        raise StreamLayoutError(
            f"{name} has stream format version {values['format_version']}, this process reads "
            f"version {FORMAT_VERSION}: controller and reader are from different phrilab versions"
        )
    if values["total_bytes"] > len(buf):
        raise StreamLayoutError(f"{name} is truncated ({len(buf)} of {values['total_bytes']} B)")
    a, n = values["layout_offset"], values["layout_bytes"]
    doc = json.loads(bytes(buf[a : a + n]).decode("utf-8"))
    return SegmentHeader(
        **values,
        record_layout=[(f, t, int(o)) for f, t, o in doc["record"]],
        event_layout=[(f, t, int(o)) for f, t, o in doc["event"]],
    )


def _check_layout(
    what: str, theirs: list[tuple[str, str, int]], size: int, dtype: np.dtype, name: str
) -> None:
    ours = layout(dtype)
    if theirs == ours and size == dtype.itemsize:
        return
    mine = {f: (t, o) for f, t, o in ours}
    other = {f: (t, o) for f, t, o in theirs}
    problems = [f"field {f!r} missing here" for f in other if f not in mine]
    problems += [f"field {f!r} missing in the segment" for f in mine if f not in other]
    problems += [
        f"field {f!r} is {other[f][0]} at byte {other[f][1]} in the segment, "
        f"{mine[f][0]} at byte {mine[f][1]} here"
        for f in mine
        if f in other and other[f] != mine[f]
    ]
    if not problems:
        problems = [f"size {size} B in the segment, {dtype.itemsize} B here (or field order)"]
    raise StreamLayoutError(
        f"{name}: the {what} layout differs from this process's: " + "; ".join(problems[:5])
    )


def read_header(name: str) -> SegmentHeader:
    """The static header of the segment `name` (for diagnostics; readers check it themselves)."""
    with _open_map(name, writable=False) as (_, mm):
        return _parse_header(mm, name)


@contextlib.contextmanager
def _open_map(name: str, *, writable: bool) -> Iterator[tuple[int, mmap.mmap]]:
    path = segment_path(name)
    try:
        fd = os.open(path, os.O_RDWR if writable else os.O_RDONLY)
    except FileNotFoundError:
        raise StreamNotFoundError(
            f"no stream segment {path} (is the controller running?)"
        ) from None
    try:
        size = os.fstat(fd).st_size
        if size == 0:
            raise StreamLayoutError(f"{name} is empty: not a phrilab stream segment")
        prot = mmap.PROT_READ | (mmap.PROT_WRITE if writable else 0)
        mm = mmap.mmap(fd, size, mmap.MAP_SHARED, prot)
        try:
            yield fd, mm
        finally:
            mm.close()
    finally:
        os.close(fd)


class _RingViews:
    """numpy views of one ring's slots in a mapped segment.

    Payloads are copied as raw bytes (`raw`, V<itemsize>) and viewed as the record dtype
    afterwards: numpy copies a structured dtype field by field, about 8x slower.
    """

    def __init__(self, mm: mmap.mmap, offset: int, capacity: int, dtype: np.dtype) -> None:
        slot = slot_dtype(dtype)
        fields = slot.fields
        assert fields is not None
        raw_slot = np.dtype(
            {
                "names": ["head", "raw", "tail"],
                "formats": ["<u8", np.dtype((np.void, dtype.itemsize)), "<u8"],
                "offsets": [fields[n][1] for n in ("head", "rec", "tail")],
                "itemsize": slot.itemsize,
            }
        )
        self.capacity = capacity
        self.dtype = dtype
        self.slots = np.frombuffer(mm, dtype=raw_slot, count=capacity, offset=offset)
        self.heads = self.slots["head"]
        self.raw = self.slots["raw"]
        self.recs = self.raw.view(dtype)  # the payloads as records (for the writer and tests)
        self.tails = self.slots["tail"]


class StreamWriter:
    """The single writer of a stream segment (the controller process).

    Creating it makes `/dev/shm/<name>`, fully initialised before the name appears. A segment
    already under that name is replaced when its writer is dead (a crashed controller) and
    refused with StreamBusyError while that writer lives: the writer holds an exclusive
    flock on the segment for its whole life, which the kernel drops when the process dies.
    `close()` marks the segment closed and unlinks it; readers keep their mappings.
    """

    def __init__(
        self,
        name: str,
        *,
        capacity: int = DEFAULT_CAPACITY,
        event_capacity: int = DEFAULT_EVENT_CAPACITY,
        status_bytes: int = DEFAULT_STATUS_BYTES,
        dtype: np.dtype = RECORD_DTYPE,
        event_dtype: np.dtype = EVENT_DTYPE,
        schema_version: int = SCHEMA_VERSION,
    ) -> None:
        check_platform()
        for what, n, least in (
            ("capacity", capacity, 1),
            ("event_capacity", event_capacity, 1),
            ("status_bytes", status_bytes, _STATUS_HEADER + 64),
        ):
            if int(n) != n or n < least:
                raise InputError(f"stream {what} must be an integer >= {least}, got {n!r}")
        self.name = name
        self.path = segment_path(name)
        self.dtype = np.dtype(dtype)
        self.event_dtype = np.dtype(event_dtype)
        self.capacity = int(capacity)
        self.event_capacity = int(event_capacity)
        self._closed = True

        layout_doc = _layout_json(self.dtype, self.event_dtype)
        rec_slot = slot_dtype(self.dtype).itemsize
        ev_slot = slot_dtype(self.event_dtype).itemsize
        status_offset = _round_up(_LAYOUT_OFFSET + len(layout_doc))
        rec_offset = _round_up(status_offset + status_bytes)
        ev_offset = _round_up(rec_offset + self.capacity * rec_slot)
        total = _round_up(ev_offset + self.event_capacity * ev_slot)
        static = _STATIC.pack(
            MAGIC,
            FORMAT_VERSION,
            schema_version,
            os.getpid(),
            time.monotonic_ns(),
            total,
            _LAYOUT_OFFSET,
            len(layout_doc),
            status_offset,
            status_bytes,
            rec_offset,
            self.dtype.itemsize,
            rec_slot,
            self.capacity,
            ev_offset,
            self.event_dtype.itemsize,
            ev_slot,
            self.event_capacity,
        )

        self._fd, self._mm = self._create(static, layout_doc, total)
        self._rec_offset = rec_offset
        self._rec_size = self.dtype.itemsize
        self._rec_slot = rec_slot
        self._ev_offset = ev_offset
        self._ev_size = self.event_dtype.itemsize
        self._ev_slot = ev_slot
        self._status_offset = status_offset
        self._status_capacity = status_bytes - _STATUS_HEADER
        self._status_seq = 0
        self._written = 0
        self._events_written = 0
        self._heartbeat = 0
        self._records = _RingViews(self._mm, rec_offset, self.capacity, self.dtype)
        self._events = _RingViews(self._mm, ev_offset, self.event_capacity, self.event_dtype)
        self._hot = np.frombuffer(self._mm, "<u8", count=_HOT_WORDS, offset=_HOT_OFFSET)
        self._status_words = np.frombuffer(self._mm, "<u8", count=2, offset=status_offset)
        self._closed = False

    def _create(self, static: bytes, layout_doc: bytes, total: int) -> tuple[int, mmap.mmap]:
        """Build the segment under a private name, lock it, then link it to its real name."""
        _remove_dead_temporaries(self.name)
        tmp = self.path.with_name(f"{self.name}.new-{os.getpid()}")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            # Allocate every page now: a full /dev/shm fails here, not as SIGBUS in the loop.
            os.posix_fallocate(fd, 0, total)
            mm = mmap.mmap(fd, total, mmap.MAP_SHARED | mmap.MAP_POPULATE)
            mm[: _STATIC.size] = static
            mm[_LAYOUT_OFFSET : _LAYOUT_OFFSET + len(layout_doc)] = layout_doc
            hot = struct.pack("<5Q", 0, 0, time.monotonic_ns(), 0, WriterState.OPEN)
            mm[_HOT_OFFSET : _HOT_OFFSET + len(hot)] = hot  # not published yet: no reader
            try:
                for _ in range(10):
                    try:
                        os.link(tmp, self.path)
                        return fd, mm
                    except FileExistsError:
                        self._replace_stale()
                raise StreamBusyError(
                    f"could not claim stream segment {self.path}: it keeps changing"
                )
            except BaseException:
                mm.close()
                raise
        except BaseException:
            os.close(fd)
            raise
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    def _replace_stale(self) -> None:
        """Unlink the segment under our name if no live writer holds it; else StreamBusyError."""
        try:
            fd = os.open(self.path, os.O_RDWR)
        except FileNotFoundError:
            return
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise
                raise StreamBusyError(
                    f"stream segment {self.path} is owned by a live writer "
                    f"(pid {_owner_pid(fd)}): is another controller running on this data directory?"
                ) from None
            try:
                if os.fstat(fd).st_ino != _inode(self.path):
                    return  # someone else replaced it meanwhile: look again
            except FileNotFoundError:
                return
            _mark_replaced(fd)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        finally:
            os.close(fd)

    # -- hot path ---------------------------------------------------------------------------

    def write(self, rec: np.ndarray | np.void) -> int:
        """Publish one record (a structured scalar or a 1-element array); returns its position.

        Head stamp, payload, tail stamp, then the write position and the heartbeat: a reader
        that sees the position sees the whole record.
        """
        if getattr(rec, "dtype", None) is not self.dtype:
            _check_dtype(rec, self.dtype, "record")
        if self._closed:
            raise StreamError(f"stream {self.name} is closed")
        n = self._written
        stamp = n + 1
        i = n % self.capacity
        off = self._rec_offset + i * self._rec_slot + _STAMP  # payload, bytes
        ring, hot = self._records, self._hot
        ring.heads[i] = stamp
        try:  # copies straight from the record's buffer; the size must be exactly one record
            self._mm[off : off + self._rec_size] = rec  # type: ignore[call-overload]
        except (IndexError, TypeError, ValueError, BufferError):
            ring.heads[i] = max(0, stamp - self.capacity)  # the slot's previous record stays
            raise InputError(f"write takes one record, got {np.size(rec)}") from None
        ring.tails[i] = stamp
        hot[_REC_WRITE] = stamp
        self._heartbeat = beats = self._heartbeat + 1
        hot[_HEARTBEAT] = beats
        hot[_HEARTBEAT_NS] = time.monotonic_ns()
        self._written = stamp
        return n

    def write_many(self, recs: np.ndarray) -> int:
        """Publish an array of records in order; returns the position of the first."""
        recs = np.asarray(recs)
        if recs.dtype != self.dtype:
            raise InputError(f"record dtype {recs.dtype} is not the stream's record dtype")
        return self._put_many(self._records, recs.reshape(-1), _REC_WRITE, "_written")

    def write_event(self, ev: np.ndarray | np.void) -> int:
        """Publish one event (EVENT_DTYPE scalar or 1-element array); returns its position."""
        if getattr(ev, "dtype", None) is not self.event_dtype:
            _check_dtype(ev, self.event_dtype, "event")
        if self._closed:
            raise StreamError(f"stream {self.name} is closed")
        n = self._events_written
        stamp = n + 1
        i = n % self.event_capacity
        off = self._ev_offset + i * self._ev_slot + _STAMP
        ring = self._events
        ring.heads[i] = stamp
        try:
            self._mm[off : off + self._ev_size] = ev  # type: ignore[call-overload]
        except (IndexError, TypeError, ValueError, BufferError):
            ring.heads[i] = max(0, stamp - self.event_capacity)
            raise InputError(f"write_event takes one event, got {np.size(ev)}") from None
        ring.tails[i] = stamp
        self._hot[_EV_WRITE] = stamp
        self._events_written = stamp
        self.beat()
        return n

    def write_events(self, evs: np.ndarray) -> int:
        """Publish an array of events in order; returns the position of the first."""
        evs = np.asarray(evs)
        if evs.dtype != self.event_dtype:
            raise InputError(f"event dtype {evs.dtype} is not the stream's event dtype")
        return self._put_many(self._events, evs.reshape(-1), _EV_WRITE, "_events_written")

    def _put_many(self, ring: _RingViews, recs: np.ndarray, word: int, counter: str) -> int:
        if self._closed:
            raise StreamError(f"stream {self.name} is closed")
        first = getattr(self, counter)
        k = len(recs)
        if k == 0:
            return first
        keep = min(k, ring.capacity)  # older ones would be overwritten within this call anyway
        pos = np.arange(first + k - keep, first + k, dtype=np.uint64)
        idx = (pos % np.uint64(ring.capacity)).astype(np.intp)
        # All heads, then all payloads, then all tails: each slot keeps the single-write order.
        ring.heads[idx] = pos + np.uint64(1)
        ring.raw[idx] = np.ascontiguousarray(recs[k - keep :]).view(ring.raw.dtype)
        ring.tails[idx] = pos + np.uint64(1)
        self._hot[word] = first + k
        setattr(self, counter, first + k)
        self.beat()
        return first

    def beat(self) -> None:
        """Advance the heartbeat without writing (every write beats already)."""
        self._heartbeat += 1
        self._hot[_HEARTBEAT] = self._heartbeat
        self._hot[_HEARTBEAT_NS] = time.monotonic_ns()

    # -- status ------------------------------------------------------------------------------

    def set_status(self, doc: Mapping[str, Any]) -> None:
        """Replace the status document (JSON; a few times per second, not every cycle).

        The stored document is `doc` plus `heartbeat` (the counter) and `written_ns`
        (CLOCK_MONOTONIC, ns). Readers get a consistent copy through the seqlock.
        """
        if self._closed:
            raise StreamError(f"stream {self.name} is closed")
        full = {**doc, "heartbeat": self._heartbeat, "written_ns": time.monotonic_ns()}
        data = json.dumps(full, separators=(",", ":"), allow_nan=False).encode("utf-8")
        if len(data) > self._status_capacity:
            raise InputError(
                f"status document is {len(data)} B, the status block holds {self._status_capacity}"
            )
        words, off = self._status_words, self._status_offset + _STATUS_HEADER
        self._status_seq += 1  # odd: being written
        words[0] = self._status_seq
        words[1] = len(data)
        self._mm[off : off + len(data)] = data
        self._status_seq += 1  # even: consistent
        words[0] = self._status_seq

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def written(self) -> int:
        """Records written since the segment was created (the next record's position)."""
        return self._written

    @property
    def events_written(self) -> int:
        return self._events_written

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Mark the segment closed and unlink it (readers keep what they mapped)."""
        if self._closed:
            return
        self._closed = True
        self._hot[_STATE] = WriterState.CLOSED
        self.beat()
        with contextlib.suppress(FileNotFoundError):
            if _inode(self.path) == os.fstat(self._fd).st_ino:
                os.unlink(self.path)
        del self._records, self._events, self._hot, self._status_words
        with contextlib.suppress(BufferError):  # a caller still holds a view: the GC unmaps
            self._mm.close()
        os.close(self._fd)  # drops the flock

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _check_dtype(rec: object, dtype: np.dtype, what: str) -> None:
    """The slow path of a write: accept an equal dtype object, refuse anything else."""
    got = getattr(rec, "dtype", None)
    if got is None or got != dtype:
        raise InputError(f"{what} dtype {got} is not the stream's {what} dtype")


def _inode(path: Path) -> int:
    return os.stat(path).st_ino


def _owner_pid(fd: int) -> int | str:
    with contextlib.suppress(OSError, struct.error):
        raw = os.pread(fd, _STATIC.size, 0)
        if raw[:8] == MAGIC:
            return int(_STATIC.unpack(raw)[3])
    return "unknown"


def _mark_replaced(fd: int) -> None:
    """Tell readers of a stale segment that a new one took its name (if it is one of ours)."""
    with contextlib.suppress(OSError, struct.error):
        raw = os.pread(fd, _STATIC.size, 0)
        if raw[:8] == MAGIC and _STATIC.unpack(raw)[1] == FORMAT_VERSION:
            # Only the low byte changes (1 -> 3), so a reader cannot see a torn value.
            os.pwrite(fd, struct.pack("<Q", WriterState.REPLACED), _HOT_OFFSET + 8 * _STATE)


def _remove_dead_temporaries(name: str) -> None:
    """Remove half-built segments of writers that died while creating one."""
    for tmp in SHM_DIR.glob(f"{name}.new-*"):
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _pid_alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


class RingCursor:
    """A reader's position in one ring (records or events). Never blocks the writer."""

    def __init__(self, hot: np.ndarray, views: _RingViews, word: int, start: Start) -> None:
        self._hot = hot
        self._views = views
        self._word = word
        self.capacity = views.capacity
        self.lost = 0  # records lost to overrun since attaching, all reads together
        self.torn = 0  # records discarded as torn since attaching
        self.position = 0
        self._empty = views.raw[:0].copy().view(views.dtype)
        self._empty.flags.writeable = False  # shared by every empty Chunk
        self.seek(start)

    def written(self) -> int:
        """The writer's published position: records written so far."""
        return int(self._hot[self._word])

    def seek(self, start: Start) -> None:
        """Move to the newest record already written, the oldest still held, or a position."""
        w = self.written()
        if start == "newest":
            self.position = max(0, w - 1)
        elif start == "oldest":
            self.position = max(0, w - self.capacity)
        elif isinstance(start, int) and not isinstance(start, bool) and start >= 0:
            self.position = start
        else:
            raise InputError(
                f"stream start must be 'newest', 'oldest' or a position, got {start!r}"
            )

    def available(self) -> int:
        """Records written and not read yet (some may be overwritten by the time of reading)."""
        return max(0, self.written() - self.position)

    def read(self, max_n: int | None = None) -> Chunk:
        """Copy the records written since the last read (at most max_n), oldest first."""
        v = self._views
        w = self.written()
        r = self.position
        lost = 0
        if r < w - self.capacity:
            lost = w - self.capacity - r
            r = w - self.capacity
        end = w if max_n is None else min(w, r + max(0, max_n))
        if end <= r:
            self.lost += lost
            self.position = max(r, self.position)
            return Chunk(self._empty, lost, 0)
        first = r % self.capacity
        where: slice | np.ndarray = slice(first, first + end - r)
        if first + end - r > self.capacity:  # wraps around the end of the ring
            where = np.arange(r, end, dtype=np.int64) % self.capacity
        # Order matters: tails, then payloads, then heads (see the module docstring).
        tails = _copy(v.tails, where)
        recs = _copy(v.raw, where).view(v.dtype)
        heads = _copy(v.heads, where)
        expected = np.arange(r + 1, end + 1, dtype=np.uint64)
        tail_ok = tails == expected
        ok = tail_ok & (heads == expected)
        n_ok = int(np.count_nonzero(ok))
        torn = int(np.count_nonzero(tail_ok)) - n_ok
        lost += end - r - n_ok - torn
        if n_ok != end - r:
            recs = recs[ok]
        self.position = end
        self.lost += lost
        self.torn += torn
        return Chunk(recs, lost, torn)


def _copy(a: np.ndarray, where: slice | np.ndarray) -> np.ndarray:
    return a[where].copy() if isinstance(where, slice) else a[where]  # fancy indexing copies


class StreamReader:
    """One reader of a stream segment, in any process; maps it read-only.

    Refuses (StreamLayoutError) a segment whose format, schema version or layouts differ from
    this process's. `start` places the record cursor, `event_start` the event cursor (default:
    the same). With `wait_s` > 0 it waits that long for the segment to appear.
    """

    def __init__(
        self,
        name: str,
        *,
        start: Start = "newest",
        event_start: Start | None = None,
        dtype: np.dtype = RECORD_DTYPE,
        event_dtype: np.dtype = EVENT_DTYPE,
        schema_version: int = SCHEMA_VERSION,
        wait_s: float = 0.0,
    ) -> None:
        check_platform()
        self.name = name
        self.path = segment_path(name)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self._fd = os.open(self.path, os.O_RDONLY)
                break
            except FileNotFoundError:
                if time.monotonic() >= deadline:
                    raise StreamNotFoundError(
                        f"no stream segment {self.path} (is the controller running?)"
                    ) from None
                time.sleep(0.005)
        try:
            size = os.fstat(self._fd).st_size
            if size == 0:
                raise StreamLayoutError(f"{name} is empty: not a phrilab stream segment")
            self._inode = os.fstat(self._fd).st_ino
            self._mm = mmap.mmap(self._fd, size, mmap.MAP_SHARED, mmap.PROT_READ)
        except BaseException:
            os.close(self._fd)
            raise
        try:
            h = self.header = _parse_header(self._mm, name)
            if h.schema_version != schema_version:
                raise StreamLayoutError(
                    f"{name} carries schema version {h.schema_version}, this process expects "
                    f"{schema_version}: controller and reader are from different phrilab versions"
                )
            _check_layout("record", h.record_layout, h.rec_size, np.dtype(dtype), name)
            _check_layout("event", h.event_layout, h.ev_size, np.dtype(event_dtype), name)
            rec_views = _RingViews(self._mm, h.rec_offset, h.rec_capacity, np.dtype(dtype))
            ev_views = _RingViews(self._mm, h.ev_offset, h.ev_capacity, np.dtype(event_dtype))
            self._hot = np.frombuffer(self._mm, "<u8", count=_HOT_WORDS, offset=_HOT_OFFSET)
            self._status_words = np.frombuffer(self._mm, "<u8", count=2, offset=h.status_offset)
            self.records = RingCursor(self._hot, rec_views, _REC_WRITE, start)
            self.events = RingCursor(
                self._hot, ev_views, _EV_WRITE, start if event_start is None else event_start
            )
        except BaseException:
            self._release()
            raise
        self._closed = False

    def read(self, max_n: int | None = None) -> Chunk:
        """New records since the last read (see RingCursor.read)."""
        return self.records.read(max_n)

    def read_events(self, max_n: int | None = None) -> Chunk:
        return self.events.read(max_n)

    def status(self, timeout_s: float = 0.1) -> dict[str, Any] | None:
        """A consistent copy of the status document; None if the writer never set one.

        Raises StreamError if it stays mid-update for timeout_s (a writer killed while writing it).
        """
        words, off = self._status_words, self.header.status_offset + _STATUS_HEADER
        limit = self.header.status_bytes - _STATUS_HEADER
        deadline = time.monotonic() + timeout_s
        while True:
            seq = int(words[0])
            if seq == 0:
                return None
            if seq % 2 == 0:
                n = int(words[1])
                data = self._mm[off : off + min(n, limit)]
                if int(words[0]) == seq and n <= limit:
                    doc: dict[str, Any] = json.loads(data)
                    return doc
            if time.monotonic() >= deadline:
                raise StreamError(f"{self.name}: the status block did not settle in {timeout_s} s")
            time.sleep(0)

    def heartbeat(self) -> Heartbeat:
        hot = self._hot
        beats = int(hot[_HEARTBEAT])
        return Heartbeat(beats, int(hot[_HEARTBEAT_NS]))

    def heartbeat_age_s(self) -> float:
        """Seconds since the writer's last write or beat (CLOCK_MONOTONIC is system-wide)."""
        return (time.monotonic_ns() - self.heartbeat().t_ns) * 1e-9

    @property
    def state(self) -> WriterState:
        return WriterState(int(self._hot[_STATE]))

    @property
    def replaced(self) -> bool:
        """Whether the segment name now points elsewhere (closed, replaced or removed)."""
        try:
            return _inode(self.path) != self._inode
        except FileNotFoundError:
            return True

    def writer_alive(self, timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S) -> bool:
        """Open, heartbeat younger than timeout_s, and the writer's pid exists."""
        return (
            self.state == WriterState.OPEN
            and self.heartbeat_age_s() <= timeout_s
            and _pid_alive(self.header.writer_pid)
        )

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        del self.records, self.events, self._hot, self._status_words
        self._release()

    def _release(self) -> None:
        with contextlib.suppress(BufferError):
            self._mm.close()
        os.close(self._fd)

    def __enter__(self) -> StreamReader:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
