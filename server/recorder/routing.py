"""Routing (the reader thread only): the records of open trials go to the writer, and a trial
is finished once its last record is read and its phase event is in too.

The controller publishes a cycle's record before its events, and the reader may see them one
poll apart, so a trial whose last record was read waits for its phase event (whose text is
the reason) at most FINISH_WAIT_S.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.wire import PHASE, phase_label
from server.models import TrialStatus
from server.recorder.open_trials import OpenTrials
from server.recorder.work import STATUS_OF_PHASE, FinishTrial, MarkRunning, Records, WorkItem

FINISH_WAIT_S = 0.25
"""A trial's last record waits at most this long for its phase event, s."""
EVENT_GRACE_S = 2.0
"""Events of a trial up to this long after its last record still belong to it, s."""


@dataclass(frozen=True)
class _Finishing:
    trial_id: int
    status: TrialStatus
    phase: int
    since: float
    """time.monotonic() its last record was read, s."""


class TrialRouter:
    """Hands the records of the open trials to the writer (`put`) and finishes them."""

    def __init__(self, open_trials: OpenTrials, put: Callable[[WorkItem], None]) -> None:
        self.open_trials = open_trials
        self.put = put
        self._recent: deque[tuple[int, float]] = deque(maxlen=16)  # (trial, finished at)
        self._phase_events: dict[int, tuple[int, str]] = {}
        """Trial id -> (code, text) of its newest phase event."""
        self._finishing: list[_Finishing] = []

    def route(self, recs: np.ndarray) -> None:
        """Send the records of open trials to the writer; a trial's last one closes it."""
        open_ = self.open_trials.ids
        if not open_:
            return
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
            self.put(Records(tid, part))
            running = (part["phase"] >= PHASE.DRIVING) & (part["phase"] < PHASE.DONE)
            if np.any(running) and self.open_trials.first_running(tid):
                self.put(MarkRunning(tid))
            if done.size:
                phase = int(phases[done[0]])
                self.open_trials.close(tid)
                now = time.monotonic()
                self._recent.append((tid, now))
                self._finishing.append(_Finishing(tid, STATUS_OF_PHASE[phase], phase, now))

    def phase_event(self, trial_id: int, code: int, text: str) -> None:
        self._phase_events[trial_id] = (code, text)

    def owns_event(self, trial_id: int, now: float) -> bool:
        """Whether an event of `trial_id` read at `now` (time.monotonic(), s) is the trial's:
        it is open, or finished just now."""
        return trial_id in self.open_trials or any(
            t == trial_id and now - at < EVENT_GRACE_S for t, at in self._recent
        )

    def release(self, force: bool = False) -> None:
        """Finish the trials whose last record was read once their phase event is in too (it
        is queued for the events table first: a trial that reads as finished has its events
        stored), or after FINISH_WAIT_S, or now (`force`: no more events will come)."""
        if not self._finishing:
            return
        now = time.monotonic()
        waiting = []
        for f in self._finishing:
            code, text = self._phase_events.get(f.trial_id, (-1, ""))
            if code == f.phase or force or now - f.since > FINISH_WAIT_S:
                reason = text if code == f.phase and text else phase_label(f.phase) or ""
                self.put(FinishTrial(f.trial_id, f.status, reason))
                self._phase_events.pop(f.trial_id, None)
            else:
                waiting.append(f)
        self._finishing = waiting
