"""The recorder's reader thread: polls the controller's stream every `poll_s` (2 ms), events
first, then records (a cycle's record is published before its events, so an event's record
is always there). It routes the records of open trials to the writer, finds phase changes and
hands them at once to the listener, and keeps the newest record and status document."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.stream import StreamError, StreamNotFoundError, StreamReader, segment_path
from controller.wire import EventKind, TrialPhase, decode_text
from server.follower import StreamFollower
from server.models import EVENT_KIND_FROM_WIRE, TrialStatus
from server.priority import prefer_cpu
from server.recorder.clock import ClockMap
from server.recorder.errors import LastError
from server.recorder.listener import RecorderListener
from server.recorder.open_trials import OpenTrials
from server.recorder.phases import PhaseTracker, runs_trial
from server.recorder.routing import TrialRouter
from server.recorder.work import EventRow, FinishTrial, StoreEvent, WorkItem, event_row

log = logging.getLogger("phrilab.server.recorder")

STATUS_PERIOD_S = 0.1
"""The status document and the writer's heartbeat are read this often, s."""
ATTACH_RETRY_S = 0.1
"""How often to look for the controller's stream while there is none, s."""
ALIVE_AT_ATTACH_S = 1.0
"""A segment whose writer's heartbeat is older than this is a dead controller's, s."""
LIVE_FLOATS = (
    "t_s",
    "x_m",
    "v_mps",
    "v_ref_mps",
    "f_int_n",
    "f_h_n",
    "m",
    "b_nspm",
    "alpha",
    "depth_m",
    "p_idle",
    "p_driving",
    "p_contact",
)
LIVE_INTS = ("seq", "trial_id", "safety_flags", "robot_seq")


class Reader:
    """Everything the reader thread owns. Other threads read `live()`, the counters and the
    status document, and post controller exits to `exits`."""

    def __init__(
        self,
        stream: str,
        *,
        open_trials: OpenTrials,
        put: Callable[[WorkItem], None],
        listener: RecorderListener,
        clock: ClockMap,
        errors: LastError,
        poll_s: float,
        recovery_attach_s: float,
        active_session: Callable[[], int | None],
        realtime: bool,
    ) -> None:
        self.stream = stream
        self.open_trials = open_trials
        self.put = put
        self.listener = listener
        self.clock = clock
        self.errors = errors
        self.poll_s = poll_s
        self.recovery_attach_s = recovery_attach_s
        self.active_session = active_session
        self.realtime = realtime
        self.priority = "normal"
        self.follower = StreamFollower(stream, retry_s=ATTACH_RETRY_S, accept=self._accept)
        self.phases = PhaseTracker(clock, listener.on_phase)
        self.router = TrialRouter(open_trials, put)
        self.stop = threading.Event()
        self.exits: deque[str] = deque()
        """Reasons of controller exits, posted by the supervisor's thread."""
        self.started_mono = time.monotonic()
        self._salvaged: set[tuple[int, int]] = set()  # dead segments already read, by writer
        self._last_rec: np.void | None = None
        self._last_seq: int | None = None
        self._status_doc: dict[str, Any] | None = None
        self._status_at = 0.0
        self.writer_alive = False
        self.records_read = 0
        self.lost = 0
        self.torn = 0
        self.seq_jumps = 0

    # ---------------------------------------------------------------- any thread

    @property
    def attached(self) -> bool:
        return self.follower.reader is not None

    def status(self) -> dict[str, Any] | None:
        """The controller's newest status document (from the stream), or None."""
        return self._status_doc

    def live(self) -> dict[str, Any]:
        """The newest record and stream state."""
        rec = self._last_rec
        phase = self.phases.phase
        out: dict[str, Any] = {
            "attached": self.attached,
            "writer_alive": self.writer_alive,
            "phase": TrialPhase(phase).label,
            "phase_code": phase,
            "label": self.phases.label,
        }
        if rec is not None:
            for name in LIVE_INTS:
                out[name] = int(rec[name])
            for name in LIVE_FLOATS:
                value = float(rec[name])
                out[name] = value if math.isfinite(value) else None
            armed = self.phases.armed_t_s
            active = TrialPhase(phase).active
            out["trial_elapsed_s"] = (
                float(rec["t_s"]) - armed if armed is not None and active else None
            )
        status = self._status_doc
        out["target_depth_m"] = status.get("target_depth_m") if status else None
        return out

    # ---------------------------------------------------------------- the thread

    def run(self) -> None:
        if self.realtime:
            self.priority = prefer_cpu()
        while True:
            stopping = self.stop.is_set()
            self._follow(time.monotonic())
            reader = self.follower.reader
            if reader is None:
                self._handle_exits()
                self._check_recovered_timeout()
                if stopping:
                    return
                time.sleep(min(0.02, self.poll_s * 10))
                continue
            try:
                self._poll(reader)
                self._handle_exits()
                self._check_recovered()
            except StreamError as exc:
                self.errors.note(f"stream: {exc}")
                self._detach(f"stream: {exc}")
            except Exception as exc:  # the reader must outlive any bug
                log.exception("recorder reader")
                self.errors.note(f"reader: {exc!r}")
            if stopping:
                self.router.release(force=True)
                return
            time.sleep(self.poll_s)

    def close(self) -> None:
        """After the thread ended."""
        self.follower.close()

    def _follow(self, now: float) -> None:
        """Attach, or reattach after the segment went away (its last records read first)."""
        try:
            step = self.follower.poll(now, last_read=self._poll)
        except StreamError as exc:  # the last read of a replaced segment
            self.errors.note(f"stream: {exc}")
            self._detach(f"stream: {exc}")
            return
        if step.detached:
            self._detached()
        if step.attached:
            assert self.follower.reader is not None
            self._attached(self.follower.reader)
        elif self.follower.error is not None and not isinstance(
            self.follower.error, StreamNotFoundError
        ):
            self.errors.note(f"stream: {self.follower.error}")

    def _accept(self, reader: StreamReader) -> bool:
        """Attach only to a live controller's segment; a dead one's is read once for the
        open trials' records it holds."""
        if reader.writer_alive(timeout_s=ALIVE_AT_ATTACH_S):
            return True
        key = (reader.header.writer_pid, reader.header.writer_start_ns)
        if key not in self._salvaged and self.open_trials:
            self._salvaged.add(key)
            self._catch_up(reader)
        return False

    def _attached(self, reader: StreamReader) -> None:
        self.phases.reset()
        self._last_seq = None
        self._last_rec = None
        self._status_doc = None
        self._status_at = 0.0
        self.clock.reset()
        self.writer_alive = True
        log.info("recorder attached to %s", segment_path(self.stream))
        self._catch_up(reader)
        self.listener.on_stream(True)
        if self._last_rec is not None:  # where the controller is now (history is not replayed)
            self.listener.on_phase(self.phases.current(self._last_rec))

    def _detach(self, reason: str) -> None:
        if self.follower.detach(reason):
            self._detached()

    def _detached(self) -> None:
        self.writer_alive = False
        self.router.release(force=True)  # no more events will come for them
        log.info("recorder detached from the controller stream")
        self.listener.on_stream(False)

    def _catch_up(self, reader: StreamReader) -> None:
        """What the ring held before we attached: records and events of open trials are
        recorded; the rest only tells the current phase."""
        self._last_rec = None
        for ev in reader.read_events().records:
            if int(ev["trial_id"]) in self.open_trials:
                self._queue_event(ev)
            if int(ev["kind"]) == EventKind.PHASE:
                self.router.phase_event(
                    int(ev["trial_id"]), int(ev["code"]), decode_text(bytes(ev["text"]))
                )
        recs = reader.read().records
        if not len(recs):
            return
        self.records_read += len(recs)
        self.router.route(recs)
        self._last_rec = recs[-1].copy()
        self._last_seq = int(recs[-1]["seq"])
        self.phases.seed(recs)

    def _poll(self, reader: StreamReader) -> None:
        events = reader.read_events().records  # first: their records are already published
        chunk = reader.read()
        seen_ns = time.monotonic_ns()
        recs = chunk.records
        self.lost += chunk.lost
        self.torn += chunk.torn
        if len(recs):
            self.records_read += len(recs)
            self.clock.observe(seen_ns, float(recs["t_s"][-1]))
        for ev in events:
            self._on_event(ev, seen_ns)
        if len(recs):
            self._on_records(recs, seen_ns)
        self.router.release()
        now = time.monotonic()
        if now - self._status_at >= STATUS_PERIOD_S:
            self._status_at = now
            self._status_doc = reader.status()
            self.writer_alive = reader.writer_alive()

    def _on_records(self, recs: np.ndarray, seen_ns: int) -> None:
        seq = recs["seq"]
        if self._last_seq is not None and int(seq[0]) != self._last_seq + 1:
            self.seq_jumps += 1
        self.seq_jumps += int(np.count_nonzero(np.diff(seq.astype(np.int64)) != 1))
        self._last_seq = int(seq[-1])
        self.router.route(recs)
        self.phases.records(recs, seen_ns)
        self._last_rec = recs[-1].copy()
        self.listener.on_progress(self.live())

    def _queue_event(self, ev: np.void) -> EventRow:
        """Queue a controller event for the events table; the row."""
        try:
            kind = EventKind(int(ev["kind"]))
        except ValueError:
            kind = EventKind.INFO
        trial_id = int(ev["trial_id"])
        value = float(ev["value"])
        in_trial = self.router.owns_event(trial_id, time.monotonic())
        row_trial = trial_id if in_trial and trial_id > 0 else None
        row = event_row(
            EVENT_KIND_FROM_WIRE[kind],
            decode_text(bytes(ev["text"])),
            trial_id=row_trial,
            session_id=self.open_trials.session_of(trial_id)
            if row_trial
            else self.active_session(),
            seq=int(ev["seq"]),
            t_s=float(ev["t_s"]),
            code=int(ev["code"]),
            value=value if math.isfinite(value) else None,
        )
        self.put(StoreEvent(row))
        return row

    def _on_event(self, ev: np.void, seen_ns: int) -> None:
        row = self._queue_event(ev)
        try:
            kind = EventKind(int(ev["kind"]))
        except ValueError:
            kind = EventKind.INFO
        trial_id = int(ev["trial_id"])
        t_s, seq, code, text = row["t_s"], row["seq"], row["code"], row["text"]
        assert t_s is not None and seq is not None and code is not None
        if kind is EventKind.PHASE:
            self.router.phase_event(trial_id, code, text or "")
            depth = row["value"] if row["value"] is not None else 0.0
            self.phases.phase_event(trial_id, code, seq, t_s, depth, seen_ns, text or "")
        elif kind is EventKind.LABEL:
            self.phases.label_event(code)
        public = {
            **{k: v for k, v in row.items() if k not in ("wall_time", "kind")},
            "kind": row["kind"].value,
            "wire_kind": kind.name.lower(),
            "controller_trial_id": trial_id,
            "wall_time": row["wall_time"].isoformat(),
            "event_mono_ns": self.clock.mono_ns(t_s),
            "detected_mono_ns": seen_ns,
        }
        self.listener.on_controller_event(public)

    # ---------------------------------------------------------------- exits and recovery

    def _handle_exits(self) -> None:
        while self.exits:
            reason = self.exits.popleft()
            for trial_id in self.open_trials.close_all():
                self.put(FinishTrial(trial_id, TrialStatus.FAULTED, reason, from_log=True))
            self.writer_alive = False

    def _abandon(self, trial_id: int, reason: str) -> None:
        self.open_trials.close(trial_id)
        self.put(FinishTrial(trial_id, TrialStatus.FAULTED, reason, from_log=True))

    def _check_recovered(self) -> None:
        """Recovered trials: keep those the controller still runs, fault the others."""
        unconfirmed = self.open_trials.unconfirmed()
        if not unconfirmed:
            return
        doc = self._status_doc
        if doc is None:
            self._check_recovered_timeout()
            return
        for trial_id in unconfirmed:
            if runs_trial(doc, trial_id):
                continue
            self._abandon(
                trial_id, "not finished when the server stopped; the controller no longer runs it"
            )
        self.open_trials.confirmed()

    def _check_recovered_timeout(self) -> None:
        if time.monotonic() - self.started_mono <= self.recovery_attach_s:
            return
        for trial_id in self.open_trials.unconfirmed():
            self._abandon(
                trial_id,
                "not finished when the server stopped; no controller came back to finish it",
            )
