"""The shared-memory stream: real segments in /dev/shm, readers and writers in real processes.

Record contents are checked against `_expected(seq)`, which builds every field from the record's
sequence number without the stream; a record mixed from two writes cannot match it.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import struct
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller import stream
from controller.errors import InputError
from controller.stream import (
    Chunk,
    StreamBusyError,
    StreamError,
    StreamLayoutError,
    StreamNotFoundError,
    StreamPlatformError,
    StreamReader,
    StreamWriter,
    WriterState,
    segment_path,
    stream_name,
)
from controller.wire import (
    EVENT_DTYPE,
    RECORD_DTYPE,
    SCHEMA_VERSION,
    EventKind,
    decode_text,
    encode_text,
    layout,
)

SPAWN = mp.get_context("spawn")
CHILD_TIMEOUT_S = 20.0


def _expected(seq: np.ndarray | int) -> np.ndarray:
    """Records whose every field is a function of seq (the oracle for content checks)."""
    s = np.atleast_1d(np.asarray(seq, dtype=np.uint64))
    rec = np.zeros(len(s), RECORD_DTYPE)
    for k, field in enumerate(RECORD_DTYPE.names or ()):
        if field == "seq":
            rec[field] = s
        elif RECORD_DTYPE[field].kind == "f":
            rec[field] = s.astype(np.float64) * (k + 1) + 0.25
        else:
            rec[field] = (s * np.uint64(k + 1) + np.uint64(k)) % np.uint64(127)
    return rec


def _consistent(records: np.ndarray) -> bool:
    return records.tobytes() == _expected(records["seq"]).tobytes()


def _write(writer: StreamWriter, first: int, n: int) -> None:
    """n records through the hot path (one write per record)."""
    recs = _expected(np.arange(first, first + n))
    for i in range(n):
        writer.write(recs[i : i + 1])


@pytest.fixture
def name() -> Iterator[str]:
    n = f"phrilab-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    yield n
    for leftover in [segment_path(n), *stream.SHM_DIR.glob(f"{n}.new-*")]:
        leftover.unlink(missing_ok=True)


def _wait_for(predicate: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return bool(predicate())


def _stop(proc: Any) -> None:
    if proc.is_alive():
        proc.kill()
    proc.join(CHILD_TIMEOUT_S)


# -- child processes (module level: the spawn context imports them by name) ----------------


def _child_read_all(name: str, n: int, out: Any) -> None:
    """Read n records from the oldest; report count, order, content, lost and torn."""
    with StreamReader(name, start="oldest", wait_s=CHILD_TIMEOUT_S) as reader:
        got: list[np.ndarray] = []
        count = 0
        deadline = time.monotonic() + CHILD_TIMEOUT_S
        while count < n and time.monotonic() < deadline:
            chunk = reader.read()
            got.append(chunk.records)
            count += len(chunk)
            time.sleep(0.0005)
        recs = np.concatenate(got) if got else np.zeros(0, RECORD_DTYPE)
        out.put(
            {
                "count": len(recs),
                "in_order": bool(np.array_equal(recs["seq"], np.arange(len(recs)))),
                "content_ok": _consistent(recs),
                "lost": reader.records.lost,
                "torn": reader.records.torn,
            }
        )


def _child_read_forever(name: str, attached: Any) -> None:
    with StreamReader(name, start="oldest", wait_s=CHILD_TIMEOUT_S) as reader:
        attached.set()
        while True:
            reader.read()
            time.sleep(0.0005)


def _child_writer(name: str, ready: Any) -> None:
    """A controller stand-in: 100 records and a status, then one record per millisecond."""
    with StreamWriter(name, capacity=1024) as writer:
        _write(writer, 0, 100)
        writer.set_status({"state": "running"})
        ready.set()
        i = 100
        while True:
            _write(writer, i, 1)
            i += 1
            time.sleep(0.001)


def _child_tight_writer(name: str, capacity: int, seconds: float, ready: Any) -> None:
    """Write as fast as possible into a small ring, then say how many."""
    with StreamWriter(name, capacity=capacity) as writer:
        ready.set()
        end = time.monotonic() + seconds
        n = 0
        while time.monotonic() < end:
            recs = _expected(np.arange(n, n + 1000))
            for i in range(1000):
                writer.write(recs[i : i + 1])
            n += 1000
        writer.set_status({"done": True, "written": writer.written})
        time.sleep(CHILD_TIMEOUT_S)  # keep the segment until the test kills us


def _child_status_writer(name: str, ready: Any, stop: Any) -> None:
    """Update the status as fast as possible with documents of varying length."""
    with StreamWriter(name, capacity=16) as writer:
        i = 0
        writer.set_status({"i": i, "pad": "", "check": 0})
        ready.set()
        while not stop.is_set():
            for _ in range(200):
                i += 1
                pad = "x" * ((i * 37) % 3000)
                writer.set_status({"i": i, "pad": pad, "check": 7 * i + len(pad)})


# -- naming and header ----------------------------------------------------------------------


def test_stream_name_is_one_per_data_directory(tmp_path: Path, monkeypatch: Any) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "a")
    monkeypatch.chdir(tmp_path)
    name_a = stream_name(tmp_path / "a")
    assert stream_name("a") == name_a
    assert stream_name("./a/") == name_a
    assert stream_name(tmp_path / "link") == name_a
    assert stream_name(tmp_path / "b") != name_a
    assert segment_path(name_a) == Path("/dev/shm") / name_a
    for bad in ["", "a/b", ".hidden"]:
        with pytest.raises(InputError, match="segment name"):
            segment_path(bad)


def test_header_round_trip_at_documented_offsets(name: str) -> None:
    with StreamWriter(name, capacity=100, event_capacity=10) as writer:
        raw = segment_path(name).read_bytes()
        # Offsets from docs/stream.md, read without the module.
        assert raw[0:8] == b"PHRISTRM"
        fmt, schema = struct.unpack_from("<II", raw, 8)
        pid, _start_ns, total = struct.unpack_from("<qQQ", raw, 16)
        lay_off, lay_n, st_off, st_n = struct.unpack_from("<4Q", raw, 40)
        rec_off, rec_size, rec_slot, rec_cap = struct.unpack_from("<4Q", raw, 72)
        ev_off, ev_size, ev_slot, ev_cap = struct.unpack_from("<4Q", raw, 104)
        assert (fmt, schema, pid, total) == (1, SCHEMA_VERSION, os.getpid(), len(raw))
        rec_n, ev_n = RECORD_DTYPE.itemsize, EVENT_DTYPE.itemsize
        assert (rec_size, rec_slot, rec_cap) == (rec_n, rec_n + 16, 100)
        assert (ev_size, ev_slot, ev_cap) == (ev_n, ev_n + 16, 10)
        doc = json.loads(raw[lay_off : lay_off + lay_n])
        assert [tuple(f) for f in doc["record"]] == layout(RECORD_DTYPE)
        assert [tuple(f) for f in doc["event"]] == layout(EVENT_DTYPE)
        # Regions in order, page aligned, not overlapping.
        assert lay_off + lay_n <= st_off and st_off + st_n <= rec_off
        assert rec_off + rec_cap * rec_slot <= ev_off and ev_off + ev_cap * ev_slot <= total
        assert all(off % 4096 == 0 for off in (st_off, rec_off, ev_off, total))
        assert struct.unpack_from("<Q", raw, 288)[0] == WriterState.OPEN

        with StreamReader(name) as reader:
            h = reader.header
            assert (h.rec_capacity, h.ev_capacity, h.writer_pid) == (100, 10, os.getpid())
            assert h.record_layout == layout(RECORD_DTYPE)
            assert h.rec_offset == rec_off and h.status_offset == st_off
            writer.write(_expected(0))
            assert struct.unpack_from("<Q", segment_path(name).read_bytes(), 256)[0] == 1


_F4_X = np.dtype([(f, "<f4" if f == "x_m" else RECORD_DTYPE[f]) for f in RECORD_DTYPE.names or ()])
_EXTRA = np.dtype(RECORD_DTYPE.descr + [("extra_n", "<f8")])
_EV_OTHER = np.dtype([("seq", "<u8"), ("t_s", "<f8")])


@pytest.mark.parametrize(
    ("writer_kwargs", "message"),
    [
        ({"schema_version": SCHEMA_VERSION + 1}, "schema version"),
        ({"dtype": _F4_X}, r"record layout.*'x_m' is <f4"),
        ({"dtype": _EXTRA}, r"record layout.*'extra_n' missing here"),
        ({"event_dtype": _EV_OTHER}, r"event layout.*missing in the segment"),
    ],
)
def test_reader_refuses_another_layout_or_version(
    name: str, writer_kwargs: dict[str, Any], message: str
) -> None:
    with StreamWriter(name, capacity=8, **writer_kwargs):
        with pytest.raises(StreamLayoutError, match=message):
            StreamReader(name)


def test_reader_refuses_other_formats_and_missing_segments(name: str) -> None:
    with pytest.raises(StreamNotFoundError, match="controller running"):
        StreamReader(name)
    segment_path(name).write_bytes(b"not a stream" * 100)
    with pytest.raises(StreamLayoutError, match="bad magic"):
        StreamReader(name)
    segment_path(name).unlink()
    with StreamWriter(name, capacity=8) as writer:
        struct.pack_into("<I", writer._mm, 8, 99)  # a future segment format
        with pytest.raises(StreamLayoutError, match="format version 99"):
            StreamReader(name)


@pytest.mark.parametrize("machine", ["aarch64", "arm64", "ppc64le", "riscv64", "i686", ""])
def test_writer_and_reader_refuse_a_weakly_ordered_machine(
    name: str, machine: str, monkeypatch: Any
) -> None:
    """The ring's lock-free protocol needs x86-64 ordering (TSO): elsewhere neither side
    starts, and no segment is made."""
    with StreamWriter(name, capacity=8):
        monkeypatch.setattr(stream.platform, "machine", lambda: machine)
        with pytest.raises(StreamPlatformError, match="x86-64 memory ordering"):
            StreamReader(name)
    with pytest.raises(StreamPlatformError, match=f"this machine is {machine or 'unknown'}"):
        StreamWriter(name, capacity=8)
    assert not segment_path(name).exists()
    monkeypatch.setattr(stream.platform, "machine", lambda: "x86_64")
    with StreamWriter(name, capacity=8), StreamReader(name):
        pass


# -- records across processes ---------------------------------------------------------------


def test_reader_in_another_process_gets_every_record_in_order(name: str) -> None:
    n = 3000
    out = SPAWN.Queue()
    with StreamWriter(name, capacity=4096) as writer:
        child = SPAWN.Process(target=_child_read_all, args=(name, n, out))
        child.start()
        try:
            for first in range(0, n, 100):  # bursts, as a loop catching up would write
                _write(writer, first, 100)
                time.sleep(0.002)
            result = out.get(timeout=CHILD_TIMEOUT_S)
            child.join(CHILD_TIMEOUT_S)
        finally:
            _stop(child)
        assert result == {"count": n, "in_order": True, "content_ok": True, "lost": 0, "torn": 0}
        assert child.exitcode == 0
        # The reader's exit left the segment alone (no resource tracker unlinking it).
        assert segment_path(name).exists()
        _write(writer, n, 1)
        with StreamReader(name, start="newest") as again:
            assert again.read().records["seq"].tolist() == [n]


def test_slow_reader_reports_exactly_the_lost_records(name: str) -> None:
    with StreamWriter(name, capacity=64, event_capacity=16) as writer:
        reader = StreamReader(name, start="oldest")
        _write(writer, 0, 200)
        chunk = reader.read()
        assert (chunk.lost, chunk.torn) == (200 - 64, 0)
        assert chunk.records["seq"].tolist() == list(range(136, 200))
        assert _consistent(chunk.records)
        _write(writer, 200, 10)
        part = reader.read(max_n=4)
        rest = reader.read()
        assert part.records["seq"].tolist() == [200, 201, 202, 203] and part.lost == 0
        assert rest.records["seq"].tolist() == list(range(204, 210)) and rest.lost == 0
        assert reader.read().records.size == 0
        assert (reader.records.lost, reader.records.torn) == (136, 0)

        events = np.zeros(40, EVENT_DTYPE)
        events["seq"] = np.arange(40)
        writer.write_events(events)
        ev = reader.read_events()
        assert ev.lost == 24 and ev.records["seq"].tolist() == list(range(24, 40))
        reader.close()


def test_late_readers_start_at_the_newest_or_the_oldest(name: str) -> None:
    with StreamWriter(name, capacity=1024) as writer:
        empty = StreamReader(name, start="newest")
        assert len(empty.read()) == 0
        _write(writer, 0, 100)
        newest = StreamReader(name, start="newest")
        oldest = StreamReader(name, start="oldest")
        at_50 = StreamReader(name, start=50)
        assert newest.read().records["seq"].tolist() == [99]
        assert oldest.read().records["seq"].tolist() == list(range(100))
        assert at_50.read().records["seq"].tolist() == list(range(50, 100))
        assert empty.read().records["seq"].tolist() == list(range(100))
        _write(writer, 100, 2000)  # the ring laps: the oldest still held is 2100 - 1024
        lapped = StreamReader(name, start="oldest")
        _write(writer, 2100, 5)
        got = lapped.read()
        assert got.records["seq"][0] == 2100 - 1024 + 5 and got.lost == 5
        assert newest.read().records["seq"].tolist()[-5:] == [2100, 2101, 2102, 2103, 2104]
        with pytest.raises(InputError, match="stream start"):
            StreamReader(name, start="middle")  # type: ignore[arg-type]
        for r in (empty, newest, oldest, at_50, lapped):
            r.close()


def test_record_overwritten_while_copied_is_torn_not_delivered(name: str) -> None:
    with StreamWriter(name, capacity=8) as writer:
        _write(writer, 0, 8)
        reader = StreamReader(name, start="oldest")
        # The writer has begun position 8 in slot 0: head stamped, payload half done, no tail.
        writer._records.heads[0] = 8 + 1
        writer._records.recs[0]["x_m"] = -1.0
        chunk = reader.read()
        assert (chunk.torn, chunk.lost) == (1, 0)
        assert chunk.records["seq"].tolist() == list(range(1, 8))
        assert _consistent(chunk.records)
        # The writer finishes position 8 (its own write overwrites the half-done slot).
        _write(writer, 8, 1)
        again = reader.read()
        assert again.records["seq"].tolist() == [8] and _consistent(again.records)
        # A tail that moved on before the copy is overrun, not torn.
        writer._records.tails[1] = 9 + 1
        late = StreamReader(name, start=1)
        got = late.read()
        assert (got.lost, got.torn) == (1, 0) and got.records["seq"].tolist() == list(range(2, 9))
        reader.close()
        late.close()


def test_concurrent_writer_never_delivers_a_mixed_record(name: str) -> None:
    """A writer in a tight loop laps a tiny ring; whatever a reader keeps must be whole."""
    ready = SPAWN.Event()
    child = SPAWN.Process(target=_child_tight_writer, args=(name, 8, 0.8, ready))
    child.start()
    try:
        assert ready.wait(CHILD_TIMEOUT_S)
        reader = StreamReader(name, start="oldest")
        start = reader.records.position
        delivered = 0
        last_seq = -1
        status = None
        while status is None:
            chunk = reader.read()
            if len(chunk):
                seqs = chunk.records["seq"].astype(np.int64)
                assert _consistent(chunk.records)
                assert seqs[0] > last_seq and np.all(np.diff(seqs) > 0)
                last_seq = int(seqs[-1])
                delivered += len(chunk)
            status = reader.status()
        final = reader.read()
        delivered += len(final)
        assert _consistent(final.records)
        assert status["written"] == reader.records.position
        # Every position the reader passed was delivered, lost or torn.
        lost, torn = reader.records.lost, reader.records.torn
        assert delivered + lost + torn == status["written"] - start
        assert delivered > 0 and lost > 0  # it really was lapped
        reader.close()
    finally:
        _stop(child)


# -- processes dying ------------------------------------------------------------------------


def test_kill_9_of_a_reader_leaves_writer_and_other_readers_working(name: str) -> None:
    n = 2000
    attached = SPAWN.Event()
    out = SPAWN.Queue()
    with StreamWriter(name, capacity=4096) as writer:
        victim = SPAWN.Process(target=_child_read_forever, args=(name, attached))
        survivor = SPAWN.Process(target=_child_read_all, args=(name, n, out))
        victim.start()
        survivor.start()
        try:
            assert attached.wait(CHILD_TIMEOUT_S)
            _write(writer, 0, n // 2)
            os.kill(victim.pid or 0, signal.SIGKILL)
            victim.join(CHILD_TIMEOUT_S)
            assert victim.exitcode == -signal.SIGKILL
            for first in range(n // 2, n, 100):
                _write(writer, first, 100)
                time.sleep(0.002)
            result = out.get(timeout=CHILD_TIMEOUT_S)
        finally:
            _stop(victim)
            _stop(survivor)
        assert result == {"count": n, "in_order": True, "content_ok": True, "lost": 0, "torn": 0}
        assert segment_path(name).exists()
        with StreamReader(name, start="newest") as late:
            assert late.read().records["seq"].tolist() == [n - 1]
            assert late.writer_alive()


def test_kill_9_of_the_writer_is_noticed_and_its_segment_replaced(name: str) -> None:
    ready = SPAWN.Event()
    child = SPAWN.Process(target=_child_writer, args=(name, ready))
    child.start()
    try:
        assert ready.wait(CHILD_TIMEOUT_S)
        reader = StreamReader(name, start="oldest")
        assert reader.header.writer_pid == child.pid
        assert reader.writer_alive() and reader.status() is not None
        with pytest.raises(StreamBusyError, match=f"live writer \\(pid {child.pid}\\)"):
            StreamWriter(name, capacity=8)
        os.kill(child.pid or 0, signal.SIGKILL)
        # Not reaped yet, so its pid still exists: the heartbeat alone must tell.
        assert _wait_for(lambda: not reader.writer_alive(timeout_s=0.1))
        assert reader.heartbeat_age_s() > 0.1
        child.join(CHILD_TIMEOUT_S)
    finally:
        _stop(child)
    beat = reader.heartbeat()
    time.sleep(0.05)
    assert reader.heartbeat() == beat  # stopped for good
    chunk = reader.read()  # what the writer left is still readable
    assert chunk.records["seq"][0] == 0 and _consistent(chunk.records)
    assert reader.status() == {"state": "running", **_status_extras(reader.status())}
    assert reader.state == WriterState.OPEN and not reader.replaced

    with StreamWriter(name, capacity=8) as successor:  # the stale segment is replaced
        assert reader.state == WriterState.REPLACED and reader.replaced
        with StreamReader(name) as fresh:
            assert fresh.header.writer_pid == os.getpid() and fresh.header.rec_capacity == 8
            successor.write(_expected(0))
            assert fresh.read().records["seq"].tolist() == [0]
    assert not segment_path(name).exists()
    reader.close()


def _status_extras(doc: dict[str, Any] | None) -> dict[str, Any]:
    assert doc is not None
    return {k: doc[k] for k in ("heartbeat", "written_ns")}


def test_second_writer_refused_in_the_same_process_and_close_unlinks(name: str) -> None:
    writer = StreamWriter(name, capacity=8)
    with pytest.raises(StreamBusyError, match="live writer"):
        StreamWriter(name, capacity=8)
    assert not list(stream.SHM_DIR.glob(f"{name}.new-*"))  # its half-built segment is gone
    reader = StreamReader(name)
    writer.close()
    assert not segment_path(name).exists()
    assert reader.state == WriterState.CLOSED and not reader.writer_alive()
    with pytest.raises(StreamError, match="closed"):
        writer.write(_expected(0))
    with pytest.raises(StreamNotFoundError):
        StreamReader(name)
    reader.close()


# -- status, events, input checks -----------------------------------------------------------


def test_status_reads_are_consistent_under_concurrent_updates(name: str) -> None:
    ready, stop = SPAWN.Event(), SPAWN.Event()
    child = SPAWN.Process(target=_child_status_writer, args=(name, ready, stop))
    child.start()
    try:
        assert ready.wait(CHILD_TIMEOUT_S)
        with StreamReader(name) as reader:
            seen: list[int] = []
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                doc = reader.status(timeout_s=1.0)
                assert doc is not None
                assert doc["check"] == 7 * doc["i"] + len(doc["pad"])
                assert len(doc["pad"]) == (doc["i"] * 37) % 3000
                seen.append(doc["i"])
        stop.set()
        child.join(CHILD_TIMEOUT_S)
    finally:
        _stop(child)
    assert seen == sorted(seen)
    assert len(set(seen)) > 10  # the reads really overlapped many updates


def test_status_before_set_and_too_large(name: str) -> None:
    with StreamWriter(name, capacity=8, status_bytes=256) as writer, StreamReader(name) as reader:
        assert reader.status() is None
        with pytest.raises(InputError, match="status document"):
            writer.set_status({"pad": "x" * 300})
        writer.set_status({"state": "idle", "rt": {"sched_fifo": False}})
        doc = reader.status()
        assert doc is not None and doc["state"] == "idle" and doc["rt"] == {"sched_fifo": False}
        assert doc["heartbeat"] == reader.heartbeat().beats


def test_events_round_trip(name: str) -> None:
    with StreamWriter(name, capacity=8, event_capacity=8) as writer:
        reader = StreamReader(name, start="oldest")
        texts = ["model loaded", "SCHED_FIFO granted", "ünïcode"]
        for i, text in enumerate(texts):
            ev = np.zeros(1, EVENT_DTYPE)
            ev["seq"], ev["kind"], ev["code"], ev["text"] = i, EventKind.INFO, i, encode_text(text)
            writer.write_event(ev[0])
        got = reader.read_events()
        assert isinstance(got, Chunk) and got.lost == 0
        assert [decode_text(t) for t in got.records["text"]] == texts
        assert got.records["code"].tolist() == [0, 1, 2]
        assert len(reader.read()) == 0  # events do not move the record cursor
        reader.close()


def test_write_rejects_other_dtypes_and_several_records(name: str) -> None:
    with StreamWriter(name, capacity=8, event_capacity=8) as writer:
        _write(writer, 0, 8)  # the ring is full: a failed write must not spoil slot 0
        with pytest.raises(InputError, match="record dtype"):
            writer.write(np.zeros(1, EVENT_DTYPE))
        with pytest.raises(InputError, match="one record, got 2"):
            writer.write(_expected(np.arange(2)))
        with pytest.raises(InputError, match="event dtype"):
            writer.write_event(_expected(0))
        with pytest.raises(InputError, match="one event, got 3"):
            writer.write_event(np.zeros(3, EVENT_DTYPE))
        with pytest.raises(InputError, match="capacity"):
            StreamWriter(name + "-x", capacity=0)
        assert (writer.written, writer.events_written) == (8, 0)
        with StreamReader(name, start="oldest") as reader:
            chunk = reader.read()
            assert (chunk.lost, chunk.torn) == (0, 0)
            assert chunk.records["seq"].tolist() == list(range(8))
            assert _consistent(chunk.records)
            equal_dtype = np.dtype(RECORD_DTYPE.descr)  # equal, not the same object
            assert equal_dtype is not RECORD_DTYPE
            writer.write(_expected(8).astype(equal_dtype)[0])  # a structured scalar
            after = reader.read()
            assert after.records["seq"].tolist() == [8] and _consistent(after.records)
