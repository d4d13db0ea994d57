"""Publishing: the cycle's record, and the events it implies, into the shared-memory stream.

Every cycle `publish` fills the one preallocated record (what the loop decided, what the
driver really sent, the timer's clock and compute time) and writes it; a phase change, a new
processed label during a trial and newly raised safety flags become events. `event` writes
any other event (commands, faults, information) stamped with the current cycle and clock.
"""

from __future__ import annotations

import numpy as np

from controller.loop import ControlLoop
from controller.sources import Observation
from controller.stream import StreamWriter
from controller.timer import CycleTimer
from controller.wire import (
    EVENT_DTYPE,
    RECORD_DTYPE,
    SURFACE_EVENT_CODE,
    EventKind,
    SafetyFlag,
    TrialPhase,
    empty_records,
    encode_text,
    safety_words,
)

_ROUTINE = int(SafetyFlag.VELOCITY_LIMIT | SafetyFlag.ACCELERATION_LIMIT)  # not events


class Publisher:
    """The controller's one writer of records and events (the loop's thread only).

    `cycle` counts the records published (the next record's seq); `trial_id` is the trial
    the next record belongs to (0 between trials). Event times are the observation's t_s.
    """

    def __init__(
        self, stream: StreamWriter, loop: ControlLoop, timer: CycleTimer, obs: Observation
    ) -> None:
        self.stream = stream
        self.loop = loop
        self.timer = timer
        self.obs = obs
        self.cycle = 0
        self.trial_id = 0
        self.events_written = 0
        self._rec = empty_records(1)
        self._fields = {name: self._rec[name] for name in RECORD_DTYPE.names or ()}
        self._ev = np.zeros(1, dtype=EVENT_DTYPE)
        self._flags_prev = 0
        self._label_prev = -1
        self._surface_trial = 0  # the trial whose surface event was written
        self._surface_by_contact = False

    def event(
        self, kind: EventKind, code: int = 0, value: float = float("nan"), text: str = ""
    ) -> None:
        ev = self._ev
        ev["seq"] = self.cycle
        ev["t_s"] = self.obs.t_s
        ev["trial_id"] = self.trial_id
        ev["value"] = value
        ev["kind"] = int(kind)
        ev["code"] = code
        ev["text"] = encode_text(text)
        self.stream.write_event(ev)
        self.events_written += 1

    @property
    def surface_found(self) -> bool:
        """The current trial's surface was found by contact (not registered at arm)."""
        return self._surface_by_contact and self._surface_trial == self.trial_id

    def _surface_event(self) -> None:
        """Once per trial, when its surface is known: where, and whether contact found it."""
        estimator = self.loop.lifecycle.estimator
        if not estimator.known:
            return
        surface = float(estimator.surface_m)
        registered = bool(estimator.registered)
        self._surface_trial = self.trial_id
        self._surface_by_contact = not registered
        how = "registered" if registered else "found by contact"
        self.event(EventKind.INFO, SURFACE_EVENT_CODE, surface, f"surface {how}")

    def publish(self, robot_seq: int, v_sent_mps: float) -> None:
        """This cycle's record (`v_sent_mps`: what the robot driver really sent, 0 when
        nothing was), then its events; the cycle count moves on."""
        loop, f, obs = self.loop, self._fields, self.obs
        f["seq"][0] = self.cycle
        f["t_s"][0] = obs.t_s
        f["trial_id"][0] = self.trial_id
        f["x_m"][0] = obs.x_m
        f["v_mps"][0] = obs.v_mps
        f["v_adm_mps"][0] = loop.v_adm
        f["v_ref_mps"][0] = v_sent_mps
        f["f_int_n"][0] = obs.f_int_n
        f["f_h_n"][0] = obs.f_h_n
        f["m"][0] = loop.m
        f["b_nspm"][0] = loop.b
        f["alpha"][0] = loop.alpha
        depth = loop.depth
        f["depth_m"][0] = depth
        f["energy_j"][0] = loop.safety.energy_j
        probs = loop.probs[0]
        f["p_idle"][0] = probs[0]
        f["p_driving"][0] = probs[1]
        f["p_contact"][0] = probs[2]
        flags = int(loop.flags)
        f["safety_flags"][0] = flags
        f["robot_seq"][0] = robot_seq
        f["raw_label"][0] = loop.raw
        label = int(loop.label)
        f["label"][0] = label
        f["truth"][0] = obs.truth
        phase = int(loop.phase)
        f["phase"][0] = phase
        timer = self.timer
        f["lateness_us"][0] = timer.lateness_ns / 1e3
        f["compute_us"][0] = timer.compute_us()
        self.stream.write(self._rec)
        if loop.changed.size:
            why = loop.lifecycle.reason[0]
            name = TrialPhase(phase).label
            self.event(EventKind.PHASE, phase, float(depth), f"{name}: {why}" if why else name)
        if self._surface_trial != self.trial_id and loop.trial_running():
            self._surface_event()
        if label != self._label_prev and loop.trial_running():
            self.event(EventKind.LABEL, label)
        self._label_prev = label
        new = flags & ~self._flags_prev & ~_ROUTINE
        if new:
            why = loop.safety.reasons[0] or safety_words(new)
            self.event(EventKind.SAFETY, new, float(obs.f_int_n), why)
        self._flags_prev = flags
        self.cycle += 1
