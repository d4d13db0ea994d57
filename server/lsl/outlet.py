"""The LSL outlets and the thread that feeds them from the controller's shared-memory stream.

    outlet = LslOutlet(Path("data"), station="lab-a", rate_hz=1000, contexts=TrialContexts(db))
    outlet.start()       # pylsl is imported here (liblsl reads LSLAPICFG at its first use)
    outlet.stop()        # a last read: the final markers (done, faulted at shutdown) go out

The thread is one more reader of the ring (a StreamFollower: it reattaches when the
controller restarts), in the server process; the controller never waits for it. Every
`poll_s` it reads the new events and records, pushes the records as one chunk of samples with
one timestamp each (their cycles' times on LSL's clock, LslClock) and each event's markers,
stamped with the time of the record whose seq the event carries (the cycle it belongs to: a
marker and its sample share a timestamp). The history the ring holds at attach is not sent;
it only tells the current trial's arm time and phase.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from controller import __version__
from controller.stream import StreamError, StreamReader, stream_name
from controller.subtask import NAMES as SUBTASKS
from controller.wire import SCHEMA_VERSION, TrialPhase
from server.follower import StreamFollower
from server.lsl.channels import CHANNELS, CYCLE_WRAP, DATA_NAME, DATA_TYPE, ArmTimes, samples
from server.lsl.clock import LslClock
from server.lsl.context import TrialContexts
from server.lsl.markers import (
    FORMAT,
    MARKER_KEYS,
    MARKER_NAME,
    MARKER_TYPE,
    PHASE_EVENTS,
    Marker,
    MarkerMaker,
)

if TYPE_CHECKING:  # pylsl (and liblsl) are loaded by LslOutlet.start(), never at import
    import pylsl

log = logging.getLogger("phrilab.server.lsl")

POLL_S: Final = 0.002
"""How often the thread reads the stream, s: bounds how late a marker reaches an inlet."""
MARKER_WAIT_S: Final = 0.5
"""A marker whose record has not come after this long goes out with its event's own time, s."""


def source_id(station: str, stream: str) -> str:
    """The stream's LSL source id: the same for a station across restarts, so an inlet (and
    LabRecorder) picks the station up again by itself."""
    return f"phrilab/{station}/{stream}"


def data_info(station: str, rate_hz: float, time_scale: float = 1.0) -> pylsl.StreamInfo:
    """The data stream's description: channels with units, codes, the clock."""
    import pylsl

    info = pylsl.StreamInfo(
        DATA_NAME,
        DATA_TYPE,
        len(CHANNELS),
        rate_hz * time_scale,  # LSL times are wall-clock: a faster simulation sends faster
        pylsl.cf_float32,
        source_id(station, "data"),
    )
    desc = info.desc()
    chans = desc.append_child("channels")
    for ch in CHANNELS:
        c = chans.append_child("channel")
        c.append_child_value("label", ch.label)
        c.append_child_value("unit", ch.unit)
        c.append_child_value("type", ch.kind)
        c.append_child_value("field", ch.field)
        c.append_child_value("meaning", ch.meaning)
    _common(desc, station)
    loop = desc.append_child("loop")
    loop.append_child_value("rate_hz", f"{rate_hz:g}")
    loop.append_child_value("time_scale", f"{time_scale:g}")
    codes = desc.append_child("codes")
    codes.append_child_value(
        "subtask", ", ".join(f"{i} {n}" for i, n in enumerate(SUBTASKS)) + ", -1 none"
    )
    codes.append_child_value("phase", ", ".join(f"{int(p)} {p.label}" for p in TrialPhase))
    codes.append_child_value("cycle_wrap", str(CYCLE_WRAP))
    desc.append_child_value(
        "clock",
        "each sample's timestamp is its cycle's input time (record t_s) on CLOCK_MONOTONIC, "
        "liblsl's local_clock",
    )
    return info


def marker_info(station: str) -> pylsl.StreamInfo:
    """The marker stream's description: the JSON format and the event names."""
    import pylsl

    info = pylsl.StreamInfo(
        MARKER_NAME,
        MARKER_TYPE,
        1,
        pylsl.IRREGULAR_RATE,
        pylsl.cf_string,
        source_id(station, "events"),
    )
    desc = info.desc()
    _common(desc, station)
    desc.append_child_value("format", FORMAT)
    desc.append_child_value("keys", ",".join(MARKER_KEYS))
    names = ["armed", *PHASE_EVENTS.values(), "estop", "safety", "reset", "fault"]
    desc.append_child_value("events", ",".join(names))
    return info


def _common(desc: pylsl.XMLElement, station: str) -> None:
    acq = desc.append_child("acquisition")
    acq.append_child_value("manufacturer", "phrilab")
    acq.append_child_value("model", "admittance-controlled collaborative drilling")
    acq.append_child_value("software_version", __version__)
    acq.append_child_value("schema_version", str(SCHEMA_VERSION))
    desc.append_child_value("station", station)


class LslOutlet:
    """Publishes the controller of `data_dir` as the LSL streams `phrilab` and
    `phrilab-events` while started.

    rate_hz: the loop rate (the data stream's nominal rate, times time_scale for a
    simulation run faster than real time). contexts: the marker text's trial context (None:
    markers without one). poll_s: how often the stream is read, s.
    """

    def __init__(
        self,
        data_dir: Path,
        *,
        station: str,
        rate_hz: float,
        time_scale: float = 1.0,
        contexts: TrialContexts | None = None,
        poll_s: float = POLL_S,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.station = station
        self.rate_hz = rate_hz
        self.time_scale = time_scale
        self.contexts = contexts or TrialContexts(None)
        self.poll_s = poll_s
        self.follower = StreamFollower(stream_name(self.data_dir), start="oldest")
        self.clock = LslClock(time_scale)
        self.maker = MarkerMaker()
        self.arms = ArmTimes()
        self.samples_pushed = 0
        self.markers_pushed = 0
        self.lost = 0
        self.torn = 0
        self.seq_jumps = 0
        self.last_error = ""
        self._data: pylsl.StreamOutlet | None = None
        self._markers: pylsl.StreamOutlet | None = None
        self._local_clock: Callable[[], float] = time.monotonic
        self._pending: list[tuple[Marker, float]] = []  # (marker, time.monotonic() queued)
        self._recent: list[tuple[np.ndarray, np.ndarray]] = []  # (seq, t_s) of 2 last reads
        self._newest_seq = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle (any thread)

    def start(self) -> None:
        """Create both outlets (they are visible on the network from now on) and the thread."""
        import pylsl

        self._local_clock = pylsl.local_clock
        self._data = pylsl.StreamOutlet(data_info(self.station, self.rate_hz, self.time_scale))
        self._markers = pylsl.StreamOutlet(marker_info(self.station))
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="lsl-outlet", daemon=True)
        self._thread.start()
        log.info(
            "LSL: streams %s and %s (source ids %s, %s)",
            DATA_NAME,
            MARKER_NAME,
            source_id(self.station, "data"),
            source_id(self.station, "events"),
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Last read, the markers still waiting sent, the outlets closed (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
        self.follower.close()
        self._data = self._markers = None  # pylsl closes an outlet when it is collected

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        data, markers = self._data, self._markers
        return {
            "running": self.running,
            "attached": self.follower.reader is not None,
            "source_ids": [source_id(self.station, "data"), source_id(self.station, "events")],
            "samples_pushed": self.samples_pushed,
            "markers_pushed": self.markers_pushed,
            "markers_waiting": len(self._pending),
            "lost": self.lost,
            "torn": self.torn,
            "seq_jumps": self.seq_jumps,
            "consumers": {
                "data": bool(data is not None and data.have_consumers()),
                "markers": bool(markers is not None and markers.have_consumers()),
            },
            "last_error": self.last_error,
        }

    # ---------------------------------------------------------------- the thread

    def _run(self) -> None:
        while True:
            stopping = self._stop.is_set()
            try:
                step = self.follower.poll(time.monotonic(), last_read=self._poll)
                if step.detached:
                    self._flush_markers()
                if step.attached:
                    assert self.follower.reader is not None
                    self._attached(self.follower.reader)
                reader = self.follower.reader
                if reader is not None:
                    self._poll(reader)
                if stopping:
                    self._flush_markers()
                    return
            except StreamError as exc:
                self._note(f"stream: {exc}")
                self.follower.detach(f"stream: {exc}")
                self._flush_markers()
            except Exception as exc:  # the outlet must outlive any bug
                log.exception("LSL outlet")
                self._note(repr(exc))
            if stopping:
                return
            time.sleep(self.poll_s)

    def _note(self, what: str) -> None:
        self.last_error = what

    def _attached(self, reader: StreamReader) -> None:
        """A (new) controller: new clock; what its ring holds only sets where it is."""
        self.clock.reset()
        self.maker.reset()
        self.arms = ArmTimes()
        self._recent = []
        self._newest_seq = -1
        for ev in reader.read_events().records:
            self.maker.markers(ev)
        chunk = reader.read()
        if len(chunk.records):
            self.clock.observe(time.monotonic_ns(), chunk.records)
            self.arms.seed(chunk.records)
            self._remember(chunk.records)

    def _poll(self, reader: StreamReader) -> None:
        events = reader.read_events().records  # first: their records are already published
        chunk = reader.read()
        seen_ns = time.monotonic_ns()
        self.lost += chunk.lost
        self.torn += chunk.torn
        recs = chunk.records
        if len(recs):
            self.clock.observe(seen_ns, recs)
            seq = recs["seq"].astype(np.int64)
            if self._newest_seq >= 0 and int(seq[0]) != self._newest_seq + 1:
                self.seq_jumps += 1
            self.seq_jumps += int(np.count_nonzero(np.diff(seq) != 1))
            block = samples(recs, self.arms)
            stamps = self.clock.seconds(recs["t_s"])
            assert self._data is not None
            self._data.push_chunk(block, stamps.tolist())
            self.samples_pushed += len(recs)
            self._remember(recs)
        now = time.monotonic()
        for ev in events:
            self._pending.extend((m, now) for m in self.maker.markers(ev))
        if self._pending:
            self._push_markers(now)

    def _remember(self, recs: np.ndarray) -> None:
        self._recent = [*self._recent[-1:], (recs["seq"].astype(np.int64), recs["t_s"].copy())]
        self._newest_seq = int(recs["seq"][-1])

    def _record_t_s(self, seq: int) -> float | None:
        """Controller time of the record `seq` if one of the last two reads had it."""
        for seqs, t_s in self._recent:
            i = int(np.searchsorted(seqs, seq))
            if i < len(seqs) and int(seqs[i]) == seq:
                return float(t_s[i])
        return None

    def _push_markers(self, now: float, force: bool = False) -> None:
        """Send each waiting marker whose record has been read (stamped with its time), or
        that waited MARKER_WAIT_S, or every one (`force`: no record will come)."""
        waiting = []
        for marker, queued in self._pending:
            t_s = self._record_t_s(marker.seq)
            if t_s is None:
                if marker.seq > self._newest_seq and not force and now - queued < MARKER_WAIT_S:
                    waiting.append((marker, queued))
                    continue
                t_s = marker.t_s  # its record was missed (lost) or never came
            stamp = (
                float(self.clock.seconds(np.array([t_s]))[0])
                if self.clock.known
                else self._local_clock()
            )
            assert self._markers is not None
            self._markers.push_sample([marker.text_for(self.contexts.get(marker.trial_id))], stamp)
            self.markers_pushed += 1
        self._pending = waiting

    def _flush_markers(self) -> None:
        if self._pending:
            self._push_markers(time.monotonic(), force=True)
