"""The recorder: the controller's shared-memory stream -> the trial database.

Two threads, so database writes never delay what the participant sees:

- the **reader** polls the stream every `poll_s` (2 ms): events first, then records (a cycle's
  record is published before its events, so an event's record is always there). It routes the
  records of open trials to the writer, finds phase changes (from whichever of record or event
  shows them first) and hands them at once to a listener (the prompt page, the operator
  console), with the event's time mapped onto CLOCK_MONOTONIC;
- the **writer** stores them: samples in chunks about every `flush_s` (0.5 s) with
  `server.samples.append_samples`, events in the events table, the trial's status as its
  phases pass, and finishes the trial on the record whose phase is done/aborted/faulted
  (end time, sample count, ground-truth onsets as `truth` labels, the detected surface).

Sequence continuity: records of a trial must follow each other seq by seq. A hole (records
overwritten in the ring before the reader got them) is filled from the controller's trial log
(`DATA/trials/trial-<id>-*.phtrial`) when it has them, else recorded as a gap with its reason.
At start-up, trials the database still shows armed or running (the server was killed) are
recovered: their missing tail comes from the trial log, and they are finished from it; one the
controller no longer runs and whose log never finished is marked faulted.

The controller's trial id is the database trial id (`trials.controller_trial_id` = `id`).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from controller.errors import InputError
from controller.stream import (
    StreamError,
    StreamNotFoundError,
    StreamReader,
    segment_path,
    stream_name,
)
from controller.subtask import CONTACT, DRIVING
from controller.trialfile import TrialFile, read_trial
from controller.triallog import find_log
from controller.wire import PHASE, RECORD_DTYPE, EventKind, TrialPhase, decode_text
from server.models import (
    EVENT_KIND_FROM_WIRE,
    Event,
    Label,
    LabelSource,
    SampleChunk,
    SampleGap,
    StudySession,
    Subtask,
    Trial,
    TrialStatus,
)
from server.models import EventKind as DbEventKind
from server.samples import append_samples, load_samples, record_gap

log = logging.getLogger("phrilab.server.recorder")

POLL_S = 0.002
"""Reader poll period, s: bounds the prompt page's share of the latency (docs/server.md)."""
FLUSH_S = 0.5
"""Samples are written as chunks about this often, s."""
STATUS_PERIOD_S = 0.1
LOG_WAIT_S = 1.0
"""How long a hole waits for the trial log (flushed every 0.25 s) to catch up, s."""
RECOVERY_ATTACH_S = 10.0
"""Recovered trials are faulted if no controller shows up to finish them within this, s."""
FINISH_WAIT_S = 0.25
"""A trial's last record waits at most this long for its phase event, s: the controller
publishes a cycle's record before its events, and the reader may see one poll apart."""
PROMPT_PRIORITY = 20
"""SCHED_FIFO priority of the threads on the prompt's path (below the controller's 40)."""


def prefer_cpu(priority: int = PROMPT_PRIORITY) -> str:
    """Give the calling thread a real-time FIFO priority, if the OS allows it (root or
    CAP_SYS_NICE); what was granted. For threads that wake, work briefly and sleep: a prompt
    update must not wait behind other processes' work on a busy station."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"normal ({exc.__class__.__name__})"
    return f"SCHED_FIFO {priority}"


STATUS_OF_PHASE = {
    int(TrialPhase.DONE): TrialStatus.COMPLETED,
    int(TrialPhase.ABORTED): TrialStatus.ABORTED,
    int(TrialPhase.FAULTED): TrialStatus.FAULTED,
}
OUTCOME_STATUS = {"done": TrialStatus.COMPLETED, "aborted": TrialStatus.ABORTED}
"""Trial-log trailer outcomes; anything else ("faulted", "interrupted") is faulted."""
UNFINISHED = (TrialStatus.ARMED, TrialStatus.RUNNING)
GAP_REASON = "lost: overwritten in the stream before the recorder read it, and not in the trial log"


@dataclass(frozen=True)
class PhaseChange:
    """The controller's trial phase changed (seen in a record or an event, whichever first)."""

    trial_id: int
    phase: int
    previous: int
    seq: int
    t_s: float
    """Controller clock of the cycle that changed it, s."""
    event_mono_ns: int | None
    """That cycle on this machine's CLOCK_MONOTONIC (estimated, see ClockMap), ns."""
    detected_mono_ns: int
    """When the reader saw it, CLOCK_MONOTONIC ns."""
    label: int
    depth_m: float
    text: str = ""


class RecorderListener:
    """Callbacks of the recorder (no-ops here). Reader-thread callbacks must be quick."""

    def on_phase(self, change: PhaseChange) -> None:
        """Reader thread, as soon as a phase change is seen."""

    def on_progress(self, live: dict[str, Any]) -> None:
        """Reader thread, after each read that brought records (throttle in the listener)."""

    def on_controller_event(self, event: dict[str, Any]) -> None:
        """Reader thread, every controller event."""

    def on_stream(self, attached: bool) -> None:
        """Reader thread: attached to a (new) controller stream, or detached from one."""

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Writer thread, after a trial's status change was committed."""


class ClockMap:
    """Controller clock -> CLOCK_MONOTONIC. The controller stamps `t_s = (now - t0) x scale`
    at the start of each cycle, so every observation `seen_ns - t_s / scale` is at least t0;
    the smallest seen is t0 plus the shortest stamp-to-read delay (~0.1 ms)."""

    def __init__(self, time_scale: float) -> None:
        self.time_scale = time_scale
        self.offset_ns: float | None = None

    def observe(self, seen_ns: int, t_s: float) -> None:
        candidate = seen_ns - t_s * 1e9 / self.time_scale
        if self.offset_ns is None or candidate < self.offset_ns:
            self.offset_ns = candidate

    def mono_ns(self, t_s: float) -> int | None:
        if self.offset_ns is None or not math.isfinite(t_s):
            return None
        return int(self.offset_ns + t_s * 1e9 / self.time_scale)


@dataclass
class _TrialState:
    """What the writer knows of one open trial."""

    trial_id: int
    session_id: int | None
    last_seq: int | None = None
    pending: list[np.ndarray] = field(default_factory=list)
    recovered: bool = False
    event_keys: set[tuple[Any, ...]] = field(default_factory=set)


def _event_key(trial_id: int | None, seq: Any, kind: str, code: Any, text: Any) -> tuple[Any, ...]:
    return (trial_id, None if seq is None else int(seq), kind, code, text or "")


class Recorder:
    """Reads the stream of the controller of `data_dir` and stores the open trials."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        data_dir: Path,
        *,
        time_scale: float = 1.0,
        listener: RecorderListener | None = None,
        poll_s: float = POLL_S,
        flush_s: float = FLUSH_S,
        recovery_attach_s: float = RECOVERY_ATTACH_S,
        active_session: Callable[[], int | None] = lambda: None,
        realtime: bool = False,
        station: str | None = None,
    ) -> None:
        self.sessions = sessions
        self.station = station
        """Only this station's unfinished trials are recovered (None: every one)."""
        self.realtime = realtime
        self.reader_priority = "normal"
        self.data_dir = Path(data_dir)
        self.log_dir = self.data_dir / "trials"
        self.stream = stream_name(self.data_dir)
        self.listener = listener or RecorderListener()
        self.poll_s = poll_s
        self.flush_s = flush_s
        self.recovery_attach_s = recovery_attach_s
        self.active_session = active_session
        self.clock = ClockMap(time_scale)
        self._q: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._lock = threading.Lock()
        self._open: frozenset[int] = frozenset()
        self._session_of: dict[int, int | None] = {}
        self._recent: deque[tuple[int, float]] = deque(maxlen=16)  # (trial, finished at)
        self._to_check: set[int] = set()  # recovered trials: does the controller still run it?
        self._trials: dict[int, _TrialState] = {}  # writer thread only
        self._events: list[dict[str, Any]] = []  # writer thread only
        self._stop = threading.Event()
        self._exits: deque[str] = deque()
        self._reader: StreamReader | None = None
        self._salvaged: set[tuple[int, int]] = set()
        self._threads: list[threading.Thread] = []
        self._started_mono = time.monotonic()
        # reader-thread state
        self._phase = int(TrialPhase.NONE)
        self._phase_seq = -1
        self._label = -1
        self._last_rec: np.void | None = None
        self._last_seq: int | None = None
        self._armed_t_s: float | None = None
        self._running_sent: set[int] = set()
        self._status_doc: dict[str, Any] | None = None
        self._status_at = 0.0
        self._writer_alive = False
        # trial id -> (code, text) of its newest phase event (a finished trial's reason)
        self._trial_phase: dict[int, tuple[int, str]] = {}
        self._finishing: list[tuple[int, TrialStatus, int, float]] = []  # waiting for it
        # counters
        self.records_read = 0
        self.lost = 0
        self.torn = 0
        self.seq_jumps = 0
        self.attaches = 0
        self.stored_records = 0
        self.recovered_records = 0
        self.gaps_recorded = 0
        self.events_stored = 0
        self.trials_finished = 0
        self.last_flush_ms = 0.0
        self.last_error: str | None = None

    # ================================================================ public API

    def start(self) -> None:
        """Find unfinished trials (recovered by the writer first), then start both threads."""
        with self.sessions() as s:
            rows = s.execute(self._unfinished()).all()
        with self._lock:
            for trial_id, session_id in rows:
                self._session_of[trial_id] = session_id
                self._to_check.add(trial_id)
            self._open = frozenset(self._session_of)
        self._started_mono = time.monotonic()
        for target, name in ((self._write_loop, "recorder-writer"), (self._read_loop, "recorder")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Last read of the stream, then every queued sample and event is written."""
        self._stop.set()
        if self._threads:
            self._threads[1].join(timeout=timeout_s)
            self._q.put(("stop",))
            self._threads[0].join(timeout=timeout_s)
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def open_trial(self, trial_id: int, session_id: int | None) -> None:
        """Record the records carrying this trial id (call before arming the controller)."""
        with self._lock:
            self._session_of[trial_id] = session_id
            self._open = self._open | {trial_id}
        self._running_sent.discard(trial_id)
        self._q.put(("open", trial_id, session_id))

    def discard_trial(self, trial_id: int) -> None:
        """The arm failed: nothing of this trial will come."""
        with self._lock:
            self._open = self._open - {trial_id}
        self._q.put(("discard", trial_id))

    def abandon(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Finish a trial the controller will not finish (what the log has is recovered)."""
        with self._lock:
            self._open = self._open - {trial_id}
            self._to_check.discard(trial_id)
        self._q.put(("abandon", trial_id, status, reason))

    def controller_exited(self, reason: str) -> None:
        """The controller died: after a last read of its stream, its open trials are faulted."""
        self._exits.append(reason)

    def store_event(
        self,
        kind: DbEventKind,
        text: str,
        *,
        trial_id: int | None = None,
        session_id: int | None = None,
        code: int | None = None,
        value: float | None = None,
        details: dict[str, Any] | None = None,
    ) -> None:
        """Queue a server-side event (prompt screens, recovery notes) for the events table."""
        self._q.put(
            (
                "event",
                {
                    "trial_id": trial_id,
                    "session_id": session_id,
                    "seq": None,
                    "t_s": None,
                    "wall_time": datetime.now(UTC),
                    "kind": kind,
                    "code": code,
                    "value": value,
                    "text": text,
                    "details": details,
                },
            )
        )

    def sync(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued so far is written (True) or timeout_s passes."""
        done = threading.Event()
        self._q.put(("sync", done))
        return done.wait(timeout_s)

    @property
    def open_trials(self) -> frozenset[int]:
        return self._open

    @property
    def attached(self) -> bool:
        return self._reader is not None

    def live(self) -> dict[str, Any]:
        """The newest record and stream state (any thread)."""
        rec = self._last_rec
        out: dict[str, Any] = {
            "attached": self._reader is not None,
            "writer_alive": self._writer_alive,
            "phase": TrialPhase(self._phase).name.lower(),
            "phase_code": self._phase,
            "label": self._label,
        }
        if rec is not None:
            for name in ("seq", "trial_id", "safety_flags", "robot_seq"):
                out[name] = int(rec[name])
            for name in (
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
            ):
                value = float(rec[name])
                out[name] = value if math.isfinite(value) else None
            armed = self._armed_t_s
            active = PHASE.ARMED <= self._phase <= PHASE.RETRACTED
            out["trial_elapsed_s"] = (
                float(rec["t_s"]) - armed if armed is not None and active else None
            )
        status = self._status_doc
        out["target_depth_m"] = status.get("target_depth_m") if status else None
        return out

    def controller_status(self) -> dict[str, Any] | None:
        """The controller's newest status document (from the stream), or None."""
        return self._status_doc

    def stats(self) -> dict[str, Any]:
        return {
            "attached": self._reader is not None,
            "stream": self.stream,
            "records_read": self.records_read,
            "lost": self.lost,
            "torn": self.torn,
            "seq_jumps": self.seq_jumps,
            "attaches": self.attaches,
            "stored_records": self.stored_records,
            "recovered_records": self.recovered_records,
            "gaps_recorded": self.gaps_recorded,
            "events_stored": self.events_stored,
            "trials_finished": self.trials_finished,
            "open_trials": sorted(self._open),
            "queued": self._q.qsize(),
            "last_flush_ms": round(self.last_flush_ms, 3),
            "reader_priority": self.reader_priority,
            "last_error": self.last_error,
        }

    # ================================================================ reader thread

    def _read_loop(self) -> None:
        if self.realtime:
            self.reader_priority = prefer_cpu()
        next_attach = 0.0
        while True:
            stopping = self._stop.is_set()
            reader = self._reader
            if reader is None:
                now = time.monotonic()
                if now >= next_attach:
                    next_attach = now + 0.1
                    self._attach()
                if self._reader is None:
                    self._handle_exits()
                    self._check_recovered_timeout()
                    if stopping:
                        return
                    time.sleep(min(0.02, self.poll_s * 10))
                    continue
                reader = self._reader
                assert reader is not None
            try:
                self._poll(reader)
                self._handle_exits()
                self._check_recovered()
                if reader.replaced:  # a new controller took the name, or it closed cleanly
                    self._poll(reader)
                    self._detach()
            except StreamError as exc:
                self._note_error(f"stream: {exc}")
                self._detach()
            except Exception as exc:  # the reader must outlive any bug
                log.exception("recorder reader")
                self._note_error(f"reader: {exc!r}")
            if stopping:
                self._release_finished(force=True)
                return
            time.sleep(self.poll_s)

    def _attach(self) -> None:
        try:
            reader = StreamReader(self.stream, start="oldest")
        except StreamNotFoundError:
            return
        except StreamError as exc:
            self._note_error(f"stream: {exc}")
            return
        if not reader.writer_alive(timeout_s=1.0):
            # A dead controller's segment: take what it holds for open trials, once.
            key = (reader.header.writer_pid, reader.header.writer_start_ns)
            if key not in self._salvaged and self._open:
                self._salvaged.add(key)
                self._catch_up(reader)
            reader.close()
            return
        self._reader = reader
        self.attaches += 1
        self._reset_tracking()
        self.clock = ClockMap(self.clock.time_scale)
        self._writer_alive = True
        log.info("recorder attached to %s", segment_path(self.stream))
        self._catch_up(reader)
        self.listener.on_stream(True)
        if self._last_rec is not None:  # where the controller is now (history is not replayed)
            rec = self._last_rec
            self.listener.on_phase(
                PhaseChange(
                    trial_id=int(rec["trial_id"]),
                    phase=self._phase,
                    previous=-1,
                    seq=int(rec["seq"]),
                    t_s=float(rec["t_s"]),
                    event_mono_ns=None,
                    detected_mono_ns=time.monotonic_ns(),
                    label=self._label,
                    depth_m=float(rec["depth_m"]),
                    text="attached",
                )
            )

    def _catch_up(self, reader: StreamReader) -> None:
        """What the ring held before we attached: records and events of open trials are
        recorded; the rest only tells the current phase."""
        self._last_rec = None
        for ev in reader.read_events().records:
            if int(ev["trial_id"]) in self._open:
                self._queue_event(ev)
            if int(ev["kind"]) == EventKind.PHASE:
                self._trial_phase[int(ev["trial_id"])] = (
                    int(ev["code"]),
                    decode_text(bytes(ev["text"])),
                )
        recs = reader.read().records
        if not len(recs):
            return
        self.records_read += len(recs)
        if self._open:
            self._route(recs)
        last = recs[-1]
        self._last_rec = last.copy()
        self._last_seq = int(last["seq"])
        self._label = int(last["label"])
        self._phase, self._phase_seq = int(last["phase"]), int(last["seq"])
        armed = np.flatnonzero(
            (recs["phase"] == PHASE.ARMED) & (recs["trial_id"] == last["trial_id"])
        )
        self._armed_t_s = float(recs["t_s"][armed[0]]) if armed.size else None

    def _detach(self) -> None:
        reader = self._reader
        self._reader = None
        self._writer_alive = False
        self._release_finished(force=True)  # no more events will come for them
        if reader is not None:
            reader.close()
            log.info("recorder detached from the controller stream")
            self.listener.on_stream(False)

    def _reset_tracking(self) -> None:
        self._phase = int(TrialPhase.NONE)
        self._phase_seq = -1
        self._last_seq = None
        self._last_rec = None
        self._status_doc = None
        self._status_at = 0.0

    def _handle_exits(self) -> None:
        while self._exits:
            reason = self._exits.popleft()
            with self._lock:
                gone = sorted(self._open)
                self._open = frozenset()
                self._to_check.clear()
            for trial_id in gone:
                self._q.put(("abandon", trial_id, TrialStatus.FAULTED, reason))
            self._writer_alive = False

    def _check_recovered(self) -> None:
        """Recovered trials: keep those the controller still runs, fault the others."""
        if not self._to_check:
            return
        doc = self._status_doc
        if doc is None:
            self._check_recovered_timeout()
            return
        running = doc.get("phase") in {p.name.lower() for p in TrialPhase if p.active} | {"homing"}
        for trial_id in sorted(self._to_check):
            if running and doc.get("trial_id") == trial_id:
                continue
            self.abandon(
                trial_id,
                TrialStatus.FAULTED,
                "not finished when the server stopped; the controller no longer runs it",
            )
        self._to_check.clear()

    def _check_recovered_timeout(self) -> None:
        if self._to_check and time.monotonic() - self._started_mono > self.recovery_attach_s:
            for trial_id in sorted(self._to_check):
                self.abandon(
                    trial_id,
                    TrialStatus.FAULTED,
                    "not finished when the server stopped; no controller came back to finish it",
                )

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
        self._release_finished()
        now = time.monotonic()
        if now - self._status_at >= STATUS_PERIOD_S:
            self._status_at = now
            self._status_doc = reader.status()
            self._writer_alive = reader.writer_alive()

    def _on_records(self, recs: np.ndarray, seen_ns: int) -> None:
        seq = recs["seq"]
        if self._last_seq is not None and int(seq[0]) != self._last_seq + 1:
            self.seq_jumps += 1
        self.seq_jumps += int(np.count_nonzero(np.diff(seq.astype(np.int64)) != 1))
        self._last_seq = int(seq[-1])
        if self._open:
            self._route(recs)
        # Phase changes after the newest one already known (an event may have been first).
        phases = recs["phase"].astype(np.int16)
        later = seq.astype(np.int64) > self._phase_seq
        if later.any():
            rows = np.flatnonzero(later)
            prev = np.concatenate(([self._phase], phases[rows][:-1]))
            for i in rows[np.flatnonzero(phases[rows] != prev)]:
                rec = recs[i]
                self._phase_changed(
                    int(rec["trial_id"]),
                    int(rec["phase"]),
                    int(rec["seq"]),
                    float(rec["t_s"]),
                    int(rec["label"]),
                    float(rec["depth_m"]),
                    seen_ns,
                    "",
                )
        last = recs[-1]
        self._last_rec = last.copy()
        self._label = int(last["label"])
        self.listener.on_progress(self.live())

    def _route(self, recs: np.ndarray) -> None:
        """Send the records of open trials to the writer; finish a trial on its last one."""
        open_ = self._open
        tids = recs["trial_id"]
        for trial_id in np.unique(tids):
            tid = int(trial_id)
            if tid not in open_:
                continue
            part = recs[tids == trial_id]
            phases = part["phase"]
            done = np.flatnonzero(phases >= PHASE.DONE)
            if done.size:
                part = part[: done[0] + 1]
            self._q.put(("records", tid, part))
            if tid not in self._running_sent and np.any(
                (part["phase"] >= PHASE.DRIVING) & (part["phase"] < PHASE.DONE)
            ):
                self._running_sent.add(tid)
                self._q.put(("running", tid))
            if done.size:
                phase = int(phases[done[0]])
                status = STATUS_OF_PHASE[phase]
                with self._lock:
                    self._open = self._open - {tid}
                    self._to_check.discard(tid)
                self._recent.append((tid, time.monotonic()))
                self._finishing.append((tid, status, phase, time.monotonic()))

    def _release_finished(self, force: bool = False) -> None:
        """Finish the trials whose last record was read once their phase event is in too (its
        text is the reason, and it is queued for the events table first: a trial that reads
        as finished has its events stored), or after FINISH_WAIT_S, or now (`force`)."""
        if not self._finishing:
            return
        now = time.monotonic()
        waiting = []
        for tid, status, phase, since in self._finishing:
            code, text = self._trial_phase.get(tid, (-1, ""))
            if code == phase or force or now - since > FINISH_WAIT_S:
                reason = text if code == phase and text else TrialPhase(phase).name.lower()
                self._q.put(("finish", tid, status, reason))
                self._trial_phase.pop(tid, None)
            else:
                waiting.append((tid, status, phase, since))
        self._finishing = waiting

    def _queue_event(self, ev: np.void) -> dict[str, Any]:
        """Queue a controller event for the events table; the row."""
        try:
            kind = EventKind(int(ev["kind"]))
        except ValueError:
            kind = EventKind.INFO
        trial_id = int(ev["trial_id"])
        value = float(ev["value"])
        now = time.monotonic()
        in_trial = trial_id in self._open or any(
            t == trial_id and now - at < 2.0 for t, at in self._recent
        )
        row_trial = trial_id if in_trial and trial_id > 0 else None
        session_id = self._session_of.get(trial_id) if row_trial else self.active_session()
        event = {
            "trial_id": row_trial,
            "session_id": session_id,
            "seq": int(ev["seq"]),
            "t_s": float(ev["t_s"]),
            "wall_time": datetime.now(UTC),
            "kind": EVENT_KIND_FROM_WIRE[kind],
            "code": int(ev["code"]),
            "value": value if math.isfinite(value) else None,
            "text": decode_text(bytes(ev["text"])),
            "details": None,
        }
        self._q.put(("event", event))
        return event

    def _on_event(self, ev: np.void, seen_ns: int) -> None:
        event = self._queue_event(ev)
        try:
            kind = EventKind(int(ev["kind"]))
        except ValueError:
            kind = EventKind.INFO
        trial_id = int(ev["trial_id"])
        t_s, seq, code, text = event["t_s"], event["seq"], event["code"], event["text"]
        value = event["value"]
        if kind is EventKind.PHASE:
            self._trial_phase[trial_id] = (code, text)
            if seq >= self._phase_seq and code != self._phase:
                depth = value if value is not None else 0.0
                self._phase_changed(trial_id, code, seq, t_s, self._label, depth, seen_ns, text)
        elif kind is EventKind.LABEL:
            self._label = code
        public = {
            **{k: v for k, v in event.items() if k not in ("wall_time", "kind")},
            "kind": event["kind"].value,
            "wire_kind": kind.name.lower(),
            "controller_trial_id": trial_id,
            "wall_time": event["wall_time"].isoformat(),
            "event_mono_ns": self.clock.mono_ns(t_s),
            "detected_mono_ns": seen_ns,
        }
        self.listener.on_controller_event(public)

    def _phase_changed(
        self,
        trial_id: int,
        phase: int,
        seq: int,
        t_s: float,
        label: int,
        depth_m: float,
        seen_ns: int,
        text: str,
    ) -> None:
        previous, self._phase, self._phase_seq = self._phase, phase, seq
        if phase == PHASE.ARMED:
            self._armed_t_s = t_s
        self.listener.on_phase(
            PhaseChange(
                trial_id=trial_id,
                phase=phase,
                previous=previous,
                seq=seq,
                t_s=t_s,
                event_mono_ns=self.clock.mono_ns(t_s),
                detected_mono_ns=seen_ns,
                label=label,
                depth_m=depth_m,
                text=text,
            )
        )

    def _note_error(self, text: str) -> None:
        if text != self.last_error:
            log.error("%s", text)
        self.last_error = text

    # ================================================================ writer thread

    def _write_loop(self) -> None:
        try:
            self._recover()
        except Exception as exc:
            log.exception("recorder recovery")
            self._note_error(f"recovery: {exc!r}")
        next_flush = time.monotonic() + self.flush_s
        stopping = False
        while True:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = self._q.get(timeout=timeout) if not stopping else self._q.get_nowait()
            except queue.Empty:
                item = None
            urgent = False
            try:
                if item is not None:
                    urgent = self._handle(item)
                    if item[0] == "stop":
                        stopping = True
                if urgent or time.monotonic() >= next_flush or (stopping and item is None):
                    self._flush()
                    next_flush = time.monotonic() + self.flush_s
                if item is not None and item[0] == "sync":
                    self._flush()
                    item[1].set()
            except Exception as exc:  # the writer must outlive any bug
                log.exception("recorder writer")
                self._note_error(f"writer: {exc!r}")
                if item is not None and item[0] == "sync":
                    item[1].set()
            if stopping and item is None:
                return

    def _handle(self, item: tuple[Any, ...]) -> bool:
        """Apply one queue item; True if it needs a flush now."""
        kind = item[0]
        if kind == "records":
            state = self._state(item[1])
            state.pending.append(item[2])
        elif kind == "event":
            self._events.append(item[1])
        elif kind == "open":
            self._state(item[1], item[2])
        elif kind == "discard":
            self._trials.pop(item[1], None)
        elif kind == "running":
            self._mark_running(item[1])
        elif kind in ("finish", "abandon"):
            _, trial_id, status, reason = item
            self._flush_trial(trial_id, fill_tail=kind == "abandon")
            self._finalize(trial_id, status, reason)
            return True
        return kind == "sync"

    def _state(self, trial_id: int, session_id: int | None = None) -> _TrialState:
        state = self._trials.get(trial_id)
        if state is None:
            with self.sessions() as s:
                state = _TrialState(trial_id, session_id, _stored_last_seq(s, trial_id))
                if session_id is None:
                    query = select(Trial.session_id).where(Trial.id == trial_id)
                    state.session_id = s.scalar(query)
            self._trials[trial_id] = state
        return state

    def _flush(self) -> None:
        started = time.perf_counter()
        for trial_id in list(self._trials):
            if self._trials[trial_id].pending:
                self._flush_trial(trial_id)
        if self._events:
            self._store_events()
        self.last_flush_ms = (time.perf_counter() - started) * 1e3

    def _flush_trial(self, trial_id: int, fill_tail: bool = False) -> None:
        state = self._state(trial_id)
        parts, state.pending = state.pending, []
        recs = np.concatenate(parts) if parts else np.zeros(0, dtype=RECORD_DTYPE)
        try:
            self._store(state, recs, fill_tail=fill_tail)
        except InputError as exc:  # out of step with the database: re-read where it stands
            with self.sessions() as s:
                state.last_seq = _stored_last_seq(s, trial_id)
            self._note_error(f"trial {trial_id}: {exc}; retrying after the stored seq")
            self._store(state, recs, fill_tail=fill_tail)
        except Exception:
            state.pending = [recs, *state.pending]  # kept for the next flush
            raise

    def _store(
        self,
        state: _TrialState,
        recs: np.ndarray,
        *,
        fill_tail: bool = False,
        logged: np.ndarray | None = None,
    ) -> int:
        """Append records after the stored ones, filling holes from the trial log (`logged`:
        its records as already read, else read here); gaps that stay are recorded. Returns
        the records stored."""
        if state.last_seq is not None and len(recs):
            recs = recs[recs["seq"].astype(np.int64) > state.last_seq]
        holes = _holes(state.last_seq, recs)
        if holes or fill_tail:
            recs = self._fill_from_log(state, recs, holes, fill_tail, logged)
        if not len(recs):
            return 0
        runs = np.split(recs, np.flatnonzero(np.diff(recs["seq"].astype(np.int64)) != 1) + 1)
        prev = state.last_seq
        with self.sessions.begin() as s:
            for run in runs:
                first = int(run["seq"][0])
                if prev is not None and first > prev + 1:
                    record_gap(s, state.trial_id, prev + 1, first - 1, GAP_REASON)
                    self.gaps_recorded += 1
                append_samples(s, state.trial_id, run)
                prev = int(run["seq"][-1])
        state.last_seq = prev
        self.stored_records += len(recs)
        return len(recs)

    def _fill_from_log(
        self,
        state: _TrialState,
        recs: np.ndarray,
        holes: list[tuple[int, int]],
        tail: bool,
        logged: np.ndarray | None = None,
    ) -> np.ndarray:
        """Records of the holes (and, with `tail`, after the newest) from the trial log."""
        need_to = max((b for _, b in holes), default=-1)
        deadline = time.monotonic() + (LOG_WAIT_S if holes and logged is None else 0.0)
        while logged is None:  # a hole: wait a little for the controller's next flush
            found = self._log_records(state.trial_id)
            if len(found) and int(found["seq"][-1]) >= need_to or time.monotonic() > deadline:
                logged = found
            else:
                time.sleep(0.1)
        if not len(logged):
            return recs
        seqs = logged["seq"].astype(np.int64)
        want = np.zeros(len(logged), dtype=bool)
        for a, b in holes:
            want |= (seqs >= a) & (seqs <= b)
        top = max(
            int(recs["seq"][-1]) if len(recs) else -1,
            -1 if state.last_seq is None else state.last_seq,
        )
        if tail:
            want |= seqs > top
        if not want.any():
            return recs
        self.recovered_records += int(want.sum())
        merged = np.concatenate([recs, logged[want]])
        order = np.argsort(merged["seq"], kind="stable")
        merged = merged[order]
        keep = np.concatenate(([True], np.diff(merged["seq"].astype(np.int64)) > 0))
        return merged[keep]

    def _log_records(self, trial_id: int) -> np.ndarray:
        """The trial's records in its trial log, up to its finishing record (empty if none)."""
        path = find_log(self.log_dir, trial_id)
        if path is None:
            return np.zeros(0, dtype=RECORD_DTYPE)
        try:
            trial = read_trial(path)
        except (InputError, OSError) as exc:
            self._note_error(f"trial log {path.name}: {exc}")
            return np.zeros(0, dtype=RECORD_DTYPE)
        return _trial_records(trial, trial_id)

    def _mark_running(self, trial_id: int) -> None:
        with self.sessions.begin() as s:
            changed = s.execute(
                update(Trial)
                .where(Trial.id == trial_id, Trial.status == TrialStatus.ARMED)
                .values(status=TrialStatus.RUNNING)
                .execution_options(synchronize_session=False)
            ).rowcount  # type: ignore[attr-defined]
        if changed:
            self.listener.on_trial_update(trial_id, TrialStatus.RUNNING, "driving")

    def _finalize(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Finish the trial: status, end time, truth labels, detected surface (once)."""
        self._store_events()
        state = self._trials.pop(trial_id, None)
        with self.sessions.begin() as s:
            trial = s.get(Trial, trial_id)
            if trial is None or trial.status not in UNFINISHED:
                return
            trial.status = status
            trial.ended_at = datetime.now(UTC)
            samples = load_samples(s, trial_id)
            if trial.surface_x_m is None:
                contact = np.flatnonzero(samples["phase"] == PHASE.CONTACT)
                if contact.size:
                    trial.surface_x_m = float(samples["x_m"][contact[0]])
            has_truth = s.scalar(
                select(func.count()).where(
                    Label.trial_id == trial_id, Label.source == LabelSource.TRUTH
                )
            )
            if not has_truth:
                for subtask, code in ((Subtask.DRIVING, DRIVING), (Subtask.CONTACT, CONTACT)):
                    onset = truth_onset(samples["truth"], code)
                    if onset is not None:
                        s.add(
                            Label(
                                trial_id=trial_id,
                                subtask=subtask,
                                onset_seq=int(samples["seq"][onset]),
                                onset_t_s=float(samples["t_s"][onset]),
                                source=LabelSource.TRUTH,
                                author="simulation ground truth",
                            )
                        )
            s.add(
                Event(
                    trial_id=trial_id,
                    session_id=trial.session_id if state is None else state.session_id,
                    kind=DbEventKind.INFO,
                    text=f"trial {status.value}: {reason}"[:500],
                    details={
                        "n_samples": int(len(samples)),
                        "first_seq": int(samples["seq"][0]) if len(samples) else None,
                        "last_seq": int(samples["seq"][-1]) if len(samples) else None,
                        "n_gaps": trial.n_gaps,
                    },
                )
            )
        self.trials_finished += 1
        self.listener.on_trial_update(trial_id, status, reason)

    def _store_events(self) -> None:
        rows, self._events = self._events, []
        fresh = []
        for row in rows:
            trial_id = row["trial_id"]
            state = self._trials.get(trial_id) if trial_id is not None else None
            if state is not None and state.recovered:
                key = _event_key(trial_id, row["seq"], row["kind"].value, row["code"], row["text"])
                if key in state.event_keys:
                    continue
                state.event_keys.add(key)
            fresh.append(row)
        if not fresh:
            return
        try:
            with self.sessions.begin() as s:
                s.execute(insert(Event), fresh)
        except Exception:
            self._events = fresh + self._events
            raise
        self.events_stored += len(fresh)

    # ---------------------------------------------------------------- recovery

    def _unfinished(self) -> Any:
        query = select(Trial.id, Trial.session_id).where(Trial.status.in_(UNFINISHED))
        if self.station is not None:  # other stations sharing the database run their own
            query = query.join(StudySession).where(StudySession.station == self.station)
        return query.order_by(Trial.id)

    def _recover(self) -> None:
        with self.sessions() as s:
            rows = s.execute(self._unfinished()).all()
        for trial_id, session_id in rows:
            try:
                self._recover_trial(trial_id, session_id)
            except Exception as exc:  # one bad trial must not stop the others
                log.exception("recovering trial %d", trial_id)
                self._note_error(f"recovering trial {trial_id}: {exc!r}")

    def _recover_trial(self, trial_id: int, session_id: int | None) -> None:
        state = self._state(trial_id, session_id)
        state.recovered = True
        with self.sessions() as s:
            for row in s.scalars(select(Event).where(Event.trial_id == trial_id)):
                state.event_keys.add(
                    _event_key(trial_id, row.seq, row.kind.value, row.code, row.text)
                )
        path = find_log(self.log_dir, trial_id)
        before = state.last_seq
        # The log is read once: a controller may still be writing it, and what is stored and
        # the outcome decided must come from the same reading (a second reading could find
        # the trial finished while the first had none of its records).
        trial_file = None
        if path is not None:
            try:
                trial_file = read_trial(path)
            except (InputError, OSError) as exc:
                self._note_error(f"trial log {path.name}: {exc}")
        logged = (
            _trial_records(trial_file, trial_id)
            if trial_file is not None
            else np.zeros(0, dtype=RECORD_DTYPE)
        )
        stored = self._store(state, np.zeros(0, dtype=RECORD_DTYPE), fill_tail=True, logged=logged)
        outcome: TrialStatus | None = None
        reason = ""
        if path is not None:
            if trial_file is not None:
                for ev in trial_file.events:
                    self._events.append(_log_event(ev, trial_id, state.session_id))
                recs = logged
                if len(recs) and int(recs["phase"][-1]) >= PHASE.DONE:
                    outcome = STATUS_OF_PHASE[int(recs["phase"][-1])]
                elif trial_file.finished:
                    got = trial_file.trailer.get("outcome", "interrupted")
                    outcome = OUTCOME_STATUS.get(got, TrialStatus.FAULTED)
                    reason = f"trial log outcome {got!r}"
        note = (
            f"recovered {stored} samples from the trial log {path.name} after a server restart "
            f"(stored up to seq {before})"
            if path is not None
            else "no trial log found after a server restart"
        )
        log.info("trial %d: %s", trial_id, note)
        self._events.append(
            {
                "trial_id": trial_id,
                "session_id": state.session_id,
                "seq": None,
                "t_s": None,
                "wall_time": datetime.now(UTC),
                "kind": DbEventKind.INFO,
                "code": None,
                "value": None,
                "text": note,
                "details": {"recovered_samples": stored, "log": path.name if path else None},
            }
        )
        self._store_events()
        if outcome is not None:
            with self._lock:
                self._open = self._open - {trial_id}
                self._to_check.discard(trial_id)
            self._finalize(
                trial_id, outcome, reason or "finished while the server was down (trial log)"
            )


def _trial_records(trial: TrialFile, trial_id: int) -> np.ndarray:
    """The trial's records in a trial log, up to its finishing record."""
    recs = trial.records[trial.records["trial_id"] == trial_id]
    done = np.flatnonzero(recs["phase"] >= PHASE.DONE)
    return recs[: done[0] + 1] if done.size else recs


def truth_onset(truth: np.ndarray, code: int) -> int | None:
    """Index of the first record where the ground truth turns into `code` (a change from
    another value; the first record is skipped: the simulation reports the previous attempt's
    state in the cycle a trial is armed)."""
    hits = np.flatnonzero((truth[1:] == code) & (truth[:-1] != code)) + 1
    return int(hits[0]) if hits.size else None


def _holes(last_seq: int | None, recs: np.ndarray) -> list[tuple[int, int]]:
    """Missing seq ranges (inclusive): after `last_seq` and inside `recs`."""
    if not len(recs):
        return []
    seq = recs["seq"].astype(np.int64)
    holes = []
    if last_seq is not None and int(seq[0]) > last_seq + 1:
        holes.append((last_seq + 1, int(seq[0]) - 1))
    for i in np.flatnonzero(np.diff(seq) > 1):
        holes.append((int(seq[i]) + 1, int(seq[i + 1]) - 1))
    return holes


def _stored_last_seq(s: Session, trial_id: int) -> int | None:
    """Newest seq the trial has stored or declared lost."""
    ends: Iterable[int | None] = (
        s.scalar(select(func.max(SampleChunk.last_seq)).where(SampleChunk.trial_id == trial_id)),
        s.scalar(select(func.max(SampleGap.last_seq)).where(SampleGap.trial_id == trial_id)),
    )
    known = [int(e) for e in ends if e is not None]
    return max(known) if known else None


def _log_event(ev: dict[str, Any], trial_id: int, session_id: int | None) -> dict[str, Any]:
    """An event of a trial log's trailer as an events-table row."""
    kind = EVENT_KIND_FROM_WIRE[EventKind[str(ev.get("kind", "info")).upper()]]
    return {
        "trial_id": trial_id,
        "session_id": session_id,
        "seq": ev.get("seq"),
        "t_s": ev.get("t_s"),
        "wall_time": datetime.now(UTC),
        "kind": kind,
        "code": ev.get("code"),
        "value": ev.get("value"),
        "text": ev.get("text"),
        "details": {"from": "trial log"},
    }
