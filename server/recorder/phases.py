"""Phase detection: the controller's current trial phase and processed label, from whichever
of a record or a phase event shows a change first (the reader thread only)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from controller.wire import PHASE, TrialPhase
from server.recorder.clock import ClockMap
from server.recorder.listener import PhaseChange


def runs_trial(status: Mapping[str, Any], trial_id: int | None = None) -> bool:
    """Whether the controller's status document shows a trial under way (TrialPhase.running;
    with `trial_id`, that trial)."""
    if trial_id is not None and status.get("trial_id") != trial_id:
        return False
    try:
        return TrialPhase.from_label(str(status.get("phase"))).running
    except ValueError:  # no phase, or one this server does not know
        return False


class PhaseTracker:
    """The newest phase (and the seq that set it), label and arming time of the stream.

    Every change after the newest known one is handed to `on_phase` at once, with its cycle's
    time on CLOCK_MONOTONIC from `clock`.
    """

    def __init__(self, clock: ClockMap, on_phase: Callable[[PhaseChange], None]) -> None:
        self.clock = clock
        self.on_phase = on_phase
        self.phase = PHASE.NONE
        self.seq = -1
        """Seq of the record or event that set `phase`."""
        self.label = -1
        self.armed_t_s: float | None = None
        """Controller time the current trial was armed (START shown), s."""

    def reset(self) -> None:
        """A new stream: no phase known yet."""
        self.phase = PHASE.NONE
        self.seq = -1

    def seed(self, recs: np.ndarray) -> None:
        """Where the stream is, from what its ring held at attach (no change is reported)."""
        last = recs[-1]
        self.label = int(last["label"])
        self.phase, self.seq = int(last["phase"]), int(last["seq"])
        armed = np.flatnonzero(
            (recs["phase"] == PHASE.ARMED) & (recs["trial_id"] == last["trial_id"])
        )
        self.armed_t_s = float(recs["t_s"][armed[0]]) if armed.size else None

    def records(self, recs: np.ndarray, seen_ns: int) -> None:
        """New records (seq order), read at `seen_ns` (CLOCK_MONOTONIC, ns)."""
        seq = recs["seq"]
        phases = recs["phase"].astype(np.int16)
        later = seq.astype(np.int64) > self.seq  # an event may have shown a change first
        if later.any():
            rows = np.flatnonzero(later)
            prev = np.concatenate(([self.phase], phases[rows][:-1]))
            for i in rows[np.flatnonzero(phases[rows] != prev)]:
                rec = recs[i]
                self._changed(
                    int(rec["trial_id"]),
                    int(rec["phase"]),
                    int(rec["seq"]),
                    float(rec["t_s"]),
                    int(rec["label"]),
                    float(rec["depth_m"]),
                    seen_ns,
                    "",
                )
        self.label = int(recs[-1]["label"])

    def phase_event(
        self,
        trial_id: int,
        phase: int,
        seq: int,
        t_s: float,
        depth_m: float,
        seen_ns: int,
        text: str,
    ) -> None:
        """A phase event (it may come before or after the record that shows it)."""
        if seq >= self.seq and phase != self.phase:
            self._changed(trial_id, phase, seq, t_s, self.label, depth_m, seen_ns, text)

    def label_event(self, label: int) -> None:
        self.label = label

    def current(self, rec: np.void) -> PhaseChange:
        """Where the controller is now (`rec`: its newest record), as a change from nothing."""
        return PhaseChange(
            trial_id=int(rec["trial_id"]),
            phase=self.phase,
            previous=-1,
            seq=int(rec["seq"]),
            t_s=float(rec["t_s"]),
            event_mono_ns=None,
            detected_mono_ns=time.monotonic_ns(),
            label=self.label,
            depth_m=float(rec["depth_m"]),
            text="attached",
        )

    def _changed(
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
        previous, self.phase, self.seq = self.phase, phase, seq
        if phase == PHASE.ARMED:
            self.armed_t_s = t_s
        self.on_phase(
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
