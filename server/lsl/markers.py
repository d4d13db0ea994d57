"""The marker stream `phrilab-events`: one JSON string per trial event (irregular rate).

    maker = MarkerMaker()
    for ev in events:                          # controller.wire.EVENT_DTYPE, in stream order
        for marker in maker.markers(ev):       # zero, one or two per event
            text = marker.text(contexts.get(marker.trial_id))

Which events become markers (`event` in the JSON):

| event | when (controller event) |
|---|---|
| armed | the arm took effect: the trial's first phase event (homing, or armed when at home) |
| start_shown | START shown: phase armed |
| driving | Driving detected: phase driving |
| contact | Contact detected: phase contact |
| target_reached | target depth reached, RETRACT shown: phase target |
| retracted | the bit back out of the surface by the margin: phase retracted |
| done / aborted / faulted | the trial ended so: phases done, aborted, faulted (text: why) |
| estop | the e-stop latched (the first safety event with the ESTOP bit until a reset) |
| safety | another safety flag newly raised (force limit, passivity, ...; text: why) |
| reset | the operator reset a stop |
| fault | the controller latched a fault (robot fault, trial log), or a command failed inside it |

Labels, commands and information events are not markers (the data stream has the labels).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from controller.wire import EventKind, SafetyFlag, TrialPhase, decode_text
from server.lsl.context import TrialContext

MARKER_NAME: Final = "phrilab-events"
MARKER_TYPE: Final = "Markers"
FORMAT: Final = "phrilab-events/1"
"""The marker text's format (a JSON object, keys in MARKER_KEYS order); in the stream's XML."""
MARKER_KEYS: Final = (
    "event",
    "participant",
    "session",
    "trial",
    "slot",
    "attempt",
    "condition",
    "phase",
    "seq",
    "t_s",
    "depth_m",
    "text",
)

PHASE_EVENTS: Final = {
    TrialPhase.ARMED: "start_shown",
    TrialPhase.DRIVING: "driving",
    TrialPhase.CONTACT: "contact",
    TrialPhase.TARGET: "target_reached",
    TrialPhase.RETRACTED: "retracted",
    TrialPhase.DONE: "done",
    TrialPhase.ABORTED: "aborted",
    TrialPhase.FAULTED: "faulted",
}
"""Phase -> marker, for phase changes after the arm."""


@dataclass(frozen=True)
class Marker:
    """One marker: what happened, at which cycle (seq) and controller time (t_s, s)."""

    event: str
    trial_id: int
    phase: str
    seq: int
    t_s: float
    depth_m: float | None
    text: str

    def text_for(self, context: TrialContext | None) -> str:
        """The marker string: a JSON object (MARKER_KEYS); participant, session, slot,
        attempt and condition are null outside a known trial."""
        doc: dict[str, Any] = {
            "event": self.event,
            "participant": context.participant if context else None,
            "session": context.session_id if context else None,
            "trial": self.trial_id or None,
            "slot": context.slot if context else None,
            "attempt": context.attempt if context else None,
            "condition": context.condition if context else None,
            "phase": self.phase,
            "seq": self.seq,
            "t_s": self.t_s,
            "depth_m": self.depth_m,
            "text": self.text,
        }
        return json.dumps(doc, separators=(",", ":"), ensure_ascii=False)


class MarkerMaker:
    """Controller events -> markers. Keeps the last phase seen, which tells the arm (the
    first phase event of a new trial) from a later homing -> armed change, and whether an
    e-stop is latched (the controller reports one in two or three safety events)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A new controller: no trial, no e-stop latched."""
        self.trial_id = 0
        self.phase = TrialPhase.NONE
        self.estopped = False

    def markers(self, ev: np.void) -> list[Marker]:
        """The markers of one event (EVENT_DTYPE), in order."""
        try:
            kind = EventKind(int(ev["kind"]))
        except ValueError:  # a newer controller's kind
            return []
        trial_id, code = int(ev["trial_id"]), int(ev["code"])
        text = decode_text(bytes(ev["text"]))
        value = float(ev["value"])

        def marker(event: str, phase: TrialPhase, depth: float | None = None) -> Marker:
            return Marker(
                event, trial_id, phase.label, int(ev["seq"]), float(ev["t_s"]), depth, text
            )

        if kind is EventKind.PHASE:
            try:
                phase = TrialPhase(code)
            except ValueError:
                return []
            depth = value if math.isfinite(value) else None
            out = []
            arm = phase in (TrialPhase.HOMING, TrialPhase.ARMED) and (
                trial_id != self.trial_id or not self.phase.running
            )
            if arm:
                out.append(marker("armed", phase, depth))
            if phase in PHASE_EVENTS:
                out.append(marker(PHASE_EVENTS[phase], phase, depth))
            self.trial_id, self.phase = trial_id, phase
            return out
        if kind is EventKind.SAFETY:
            if code & SafetyFlag.ESTOP:
                first, self.estopped = not self.estopped, True
                return [marker("estop", self.phase)] if first else []
            if not code:
                self.estopped = False
                return [marker("reset", self.phase)]
            return [marker("safety", self.phase)]
        if kind is EventKind.FAULT:
            return [marker("fault", self.phase)]
        return []
