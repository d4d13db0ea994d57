"""The Recorder: the reader and writer threads of one data directory's controller stream,
and what the rest of the server asks of them."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from controller.stream import stream_name
from server.models import EventKind, TrialStatus
from server.recorder.clock import ClockMap
from server.recorder.errors import LastError
from server.recorder.listener import RecorderListener
from server.recorder.open_trials import OpenTrials
from server.recorder.reader import Reader
from server.recorder.recovery import Recovery
from server.recorder.store import TrialStore
from server.recorder.work import (
    DiscardTrial,
    FinishTrial,
    OpenTrial,
    Stop,
    StoreEvent,
    Sync,
    event_row,
)
from server.recorder.writer import Writer

POLL_S = 0.002
"""Reader poll period, s: bounds the prompt page's share of the latency (docs/server.md)."""
FLUSH_S = 0.5
"""Samples are written as chunks about this often, s."""
RECOVERY_ATTACH_S = 10.0
"""Recovered trials are faulted if no controller shows up to finish them within this, s."""


class Recorder:
    """Reads the stream of the controller of `data_dir` and stores the open trials.

    time_scale: the simulation's speed-up (controller seconds per wall second).
    active_session: the station's running session, for events outside any trial.
    realtime: give the reader thread a real-time priority if the OS allows.
    station: only this station's unfinished trials are recovered (None: every one).
    """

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
        self.realtime = realtime
        self.data_dir = Path(data_dir)
        self.stream = stream_name(self.data_dir)
        self.listener = listener or RecorderListener()
        self.clock = ClockMap(time_scale)
        self.errors = LastError()
        self.trials = OpenTrials()
        store = TrialStore(sessions, self.data_dir / "trials", self.listener, self.errors)
        self.recovery = Recovery(sessions, store, self.trials, station)
        self.writer = Writer(store, self.recovery, flush_s)
        self.reader = Reader(
            self.stream,
            open_trials=self.trials,
            put=self.writer.put,
            listener=self.listener,
            clock=self.clock,
            errors=self.errors,
            poll_s=poll_s,
            recovery_attach_s=recovery_attach_s,
            active_session=active_session,
            realtime=realtime,
        )
        self._reader_thread: threading.Thread | None = None
        self._writer_thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Find unfinished trials (recovered by the writer first), then start both threads."""
        self.trials.recovered(self.recovery.rows())
        self.reader.started_mono = time.monotonic()
        self._writer_thread = threading.Thread(
            target=self.writer.run, name="recorder-writer", daemon=True
        )
        self._reader_thread = threading.Thread(target=self.reader.run, name="recorder", daemon=True)
        self._writer_thread.start()
        self._reader_thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Last read of the stream, then every queued sample and event is written."""
        self.reader.stop.set()
        if self._reader_thread is not None and self._writer_thread is not None:
            self._reader_thread.join(timeout=timeout_s)
            self.writer.put(Stop())
            self._writer_thread.join(timeout=timeout_s)
        self.reader.close()

    # ---------------------------------------------------------------- trials (any thread)

    def open_trial(self, trial_id: int, session_id: int | None) -> None:
        """Record the records carrying this trial id (call before arming the controller)."""
        self.trials.open(trial_id, session_id)
        self.writer.put(OpenTrial(trial_id, session_id))

    def discard_trial(self, trial_id: int) -> None:
        """The arm failed: nothing of this trial will come."""
        self.trials.discard(trial_id)
        self.writer.put(DiscardTrial(trial_id))

    def abandon(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Finish a trial the controller will not finish (what the log has is recovered)."""
        self.trials.close(trial_id)
        self.writer.put(FinishTrial(trial_id, status, reason, from_log=True))

    def controller_exited(self, reason: str) -> None:
        """The controller died: after a last read of its stream, its open trials are faulted."""
        self.reader.exits.append(reason)

    def store_event(
        self,
        kind: EventKind,
        text: str,
        *,
        trial_id: int | None = None,
        session_id: int | None = None,
        code: int | None = None,
        value: float | None = None,
        details: dict[str, Any] | None = None,
    ) -> None:
        """Queue a server-side event (prompt screens, recovery notes) for the events table."""
        row = event_row(
            kind,
            text,
            trial_id=trial_id,
            session_id=session_id,
            code=code,
            value=value,
            details=details,
        )
        self.writer.put(StoreEvent(row))

    def sync(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued so far is written (True) or timeout_s passes."""
        item = Sync()
        self.writer.put(item)
        return item.done.wait(timeout_s)

    # ---------------------------------------------------------------- state (any thread)

    @property
    def open_trials(self) -> frozenset[int]:
        return self.trials.ids

    @property
    def attached(self) -> bool:
        return self.reader.attached

    @property
    def records_read(self) -> int:
        return self.reader.records_read

    @property
    def lost(self) -> int:
        return self.reader.lost

    @property
    def reader_priority(self) -> str:
        return self.reader.priority

    def live(self) -> dict[str, Any]:
        """The newest record and stream state."""
        return self.reader.live()

    def controller_status(self) -> dict[str, Any] | None:
        """The controller's newest status document (from the stream), or None."""
        return self.reader.status()

    def stats(self) -> dict[str, Any]:
        reader, store = self.reader, self.writer.store
        return {
            "attached": reader.attached,
            "stream": self.stream,
            "records_read": reader.records_read,
            "lost": reader.lost,
            "torn": reader.torn,
            "seq_jumps": reader.seq_jumps,
            "attaches": reader.follower.attaches,
            "stored_records": store.stored_records,
            "recovered_records": store.recovered_records,
            "gaps_recorded": store.gaps_recorded,
            "events_stored": store.events_stored,
            "trials_finished": store.trials_finished,
            "open_trials": sorted(self.trials.ids),
            "queued": self.writer.queue.qsize(),
            "last_flush_ms": round(self.writer.last_flush_ms, 3),
            "reader_priority": reader.priority,
            "last_error": self.errors.text,
            "storage": self.writer.storage(),
        }

    def storage(self) -> dict[str, Any]:
        """Whether the database takes the writer's writes now (Writer.storage)."""
        return self.writer.storage()
