"""Records and events: what the controller publishes every cycle (shared-memory ring, trial
log, trial files, sample chunks), with units in the field names.

- `RECORD_DTYPE`: one loop cycle (controller -> server, files);
- `EVENT_DTYPE`: one event (phase change, label, safety event, command, fault), stamped with
  the controller's cycle and clock (controller -> server, files);
- `TrialPhase`, `SafetyFlag`, `EventKind`: the integer codes those records carry.

Readers and writers check `SCHEMA_VERSION`; a change to any layout here bumps it (the .phtrial
files and the database's sample chunks store it).
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from types import SimpleNamespace
from typing import Final

import numpy as np

SCHEMA_VERSION: Final = 1

RECORD_DTYPE: Final = np.dtype(
    [
        ("seq", "<u8"),  # loop cycle number since the controller process started
        ("t_s", "<f8"),  # controller clock, s (monotonic since process start; sim: plant time)
        ("trial_id", "<i8"),  # 0 when no trial is running
        ("x_m", "<f8"),  # position along the drilling axis X, m (robot frame)
        ("v_mps", "<f8"),  # measured velocity along X, m/s
        ("v_adm_mps", "<f8"),  # admittance output before safety, m/s
        ("v_ref_mps", "<f8"),  # velocity command sent to the robot (after safety), m/s
        ("f_int_n", "<f8"),  # interaction force F_int (robot-side sensor), N
        ("f_h_n", "<f8"),  # human force F_h (handle sensor), N
        ("m", "<f8"),  # admittance mass, kg s^(alpha-1)
        ("b_nspm", "<f8"),  # admittance damping, N s/m
        ("alpha", "<f8"),  # fractional order, 0 < alpha <= 1
        ("depth_m", "<f8"),  # drill depth below the surface, m (0 before Contact)
        ("energy_j", "<f8"),  # passivity observer: energy into the controller port, J
        ("p_idle", "<f4"),  # class probabilities from the subtask source
        ("p_driving", "<f4"),
        ("p_contact", "<f4"),
        ("compute_us", "<f4"),  # this cycle's compute time, us
        ("lateness_us", "<f4"),  # how late this cycle started, us
        ("safety_flags", "<u4"),  # SafetyFlag bits
        ("robot_seq", "<u4"),  # sequence number of the robot state packet used
        ("raw_label", "<i1"),  # subtask source's label (controller.subtask codes)
        ("label", "<i1"),  # processed label (after the subtask processor)
        ("truth", "<i1"),  # ground truth (simulation only), -1 unknown
        ("phase", "<i1"),  # TrialPhase
    ]
)
"""One control cycle. Little-endian, fixed size (a multiple of 8 bytes)."""

EVENT_TEXT_BYTES: Final = 96

EVENT_DTYPE: Final = np.dtype(
    [
        ("seq", "<u8"),  # loop cycle at which the event happened
        ("t_s", "<f8"),  # controller clock, s
        ("trial_id", "<i8"),
        ("value", "<f8"),  # kind-specific number (depth at RETRACT, force at a limit, ...)
        ("kind", "<u2"),  # EventKind
        ("_pad", "V2"),
        ("code", "<i4"),  # kind-specific code (new TrialPhase, SafetyFlag bit, ...)
        ("text", f"S{EVENT_TEXT_BYTES}"),  # UTF-8, NUL padded
    ]
)
"""One event. Little-endian, fixed size."""


class TrialPhase(IntEnum):
    """Trial lifecycle in the controller; the prompt page follows it."""

    NONE = 0  # no trial: station idle, robot holds still
    HOMING = 1  # trial armed, robot moving to its start position; START not yet shown
    ARMED = 2  # START shown, waiting for Driving
    DRIVING = 3  # Driving detected, START hidden
    CONTACT = 4  # Contact detected, depth progress shown
    TARGET = 5  # target depth reached, RETRACT shown
    RETRACTED = 6  # bit back out of the material by the margin
    DONE = 7
    ABORTED = 8
    FAULTED = 9

    @property
    def finished(self) -> bool:
        return self in (TrialPhase.DONE, TrialPhase.ABORTED, TrialPhase.FAULTED)

    @property
    def active(self) -> bool:
        """The participant is driving the robot through the admittance controller."""
        return TrialPhase.ARMED <= self <= TrialPhase.RETRACTED

    @property
    def running(self) -> bool:
        """A trial is under way (homing included): the one definition of "trial is running"
        for the controller, the recorder and the experiment manager."""
        return TrialPhase.HOMING <= self <= TrialPhase.RETRACTED

    @property
    def label(self) -> str:
        """The phase as files, the API and the status document spell it ("contact")."""
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> TrialPhase:
        """The phase of a label ("contact"); ValueError naming an unknown one."""
        try:
            return cls[label.upper()]
        except KeyError:
            raise ValueError(f"unknown trial phase {label!r}") from None


def phase_label(code: int) -> str | None:
    """The label of a phase code, None for a code no phase has (a newer controller's)."""
    try:
        return TrialPhase(code).label
    except ValueError:
        return None


class SafetyFlag(IntFlag):
    """Why the safety layer changed a command or stopped the robot (bits of `safety_flags`)."""

    NONE = 0
    VELOCITY_LIMIT = 1 << 0  # |v_ref| clamped to the velocity limit
    ACCELERATION_LIMIT = 1 << 1  # v_ref change rate limited
    FORCE_LIMIT = 1 << 2  # |F_int| or |F_h| above its limit: safe stop
    WORKSPACE = 1 << 3  # x at a workspace bound: motion further out blocked
    ESTOP = 1 << 4  # latched emergency stop: v_ref = 0 until reset
    NONFINITE = 1 << 5  # NaN/Inf in an input: safe stop
    SOURCE_FALLBACK = 1 << 6  # subtask source stale/invalid: Contact parameters used
    PASSIVITY = 1 << 7  # passivity observer: the controller generated energy
    ROBOT_FAULT = 1 << 8  # robot reported a fault or state stopped arriving
    LOG_FAULT = 1 << 9  # the durable trial log could not be written
    PARAMETER_INVALID = 1 << 10  # a scheduled parameter was invalid: last valid kept
    DEPTH_LIMIT = 1 << 11  # depth at the limit (target + margin): motion further in blocked

    @property
    def stops(self) -> bool:
        """Whether this flag set forces v_ref to zero."""
        return bool(self & STOPPING_FLAGS)


PHASE: Final = SimpleNamespace(**{p.name: int(p) for p in TrialPhase})
"""Phase codes as plain ints (enum attribute lookups are slow on the loop's hot path)."""

STOPPING_FLAGS: Final = (
    SafetyFlag.FORCE_LIMIT | SafetyFlag.ESTOP | SafetyFlag.NONFINITE | SafetyFlag.ROBOT_FAULT
)


class EventKind(IntEnum):
    PHASE = 1  # code: new TrialPhase
    LABEL = 2  # code: new processed label
    SAFETY = 3  # code: SafetyFlag bits newly raised; text: reason
    COMMAND = 4  # text: command accepted (arm, abort, estop, ...)
    FAULT = 5  # code: SafetyFlag bit; value: the Fault (controller.wire.faults); text: what
    INFO = 6  # text: anything worth keeping (model loaded, OS grants, ...)


REACHED_TARGET: Final = (TrialPhase.TARGET, TrialPhase.RETRACTED)
"""Phases a trial is in only after it reached the target depth (ABORTED and FAULTED are
numerically above TARGET but say nothing of the depth: never compare phases with >=)."""


def target_index(phase: np.ndarray) -> int | None:
    """Index of the first record at the target depth (RETRACT shown), None if never."""
    hit = np.flatnonzero(np.isin(phase, REACHED_TARGET))
    return int(hit[0]) if hit.size else None


SURFACE_EVENT_CODE: Final = 1000
"""`code` of the INFO event a trial gets once its workpiece surface is known (registered at
arm, or found by the depth estimator's contact criterion); `value`: the surface X, m (robot
frame). Clear of the Fault codes other INFO events carry."""


def safety_words(bits: int) -> str:
    """SafetyFlag bits as words for people ("e-stop, force limit"); "none" for 0."""
    names = [SAFETY_WORDS.get(f, (f.name or "").lower()) for f in SafetyFlag if f and bits & f]
    unknown = bits & ~sum(int(f) for f in SafetyFlag)
    if unknown:
        names.append(f"unknown flag bits {unknown:#x}")
    return ", ".join(names) or "none"


SAFETY_WORDS: Final[dict[SafetyFlag, str]] = {
    SafetyFlag.VELOCITY_LIMIT: "velocity limit",
    SafetyFlag.ACCELERATION_LIMIT: "acceleration limit",
    SafetyFlag.FORCE_LIMIT: "force limit",
    SafetyFlag.WORKSPACE: "workspace",
    SafetyFlag.ESTOP: "E-STOP",
    SafetyFlag.NONFINITE: "non-finite input",
    SafetyFlag.SOURCE_FALLBACK: "source fallback",
    SafetyFlag.PASSIVITY: "passivity",
    SafetyFlag.ROBOT_FAULT: "robot fault",
    SafetyFlag.LOG_FAULT: "log fault",
    SafetyFlag.PARAMETER_INVALID: "parameter invalid",
    SafetyFlag.DEPTH_LIMIT: "depth limit",
}
"""What people read for each safety flag (the console's SAFETY_NAMES come from here)."""


def empty_records(n: int) -> np.ndarray:
    """n zeroed records, labels and truth set to unknown (-1)."""
    rec = np.zeros(n, dtype=RECORD_DTYPE)
    rec["raw_label"] = -1
    rec["label"] = -1
    rec["truth"] = -1
    return rec


def encode_text(text: str) -> bytes:
    """Event text as NUL-padded UTF-8, cut on a character boundary to fit. A character UTF-8
    cannot hold (a lone surrogate from a peer's JSON) becomes "?": an event never raises."""
    raw = text.encode("utf-8", errors="replace")
    if len(raw) <= EVENT_TEXT_BYTES:
        return raw
    return raw[:EVENT_TEXT_BYTES].decode("utf-8", errors="ignore").encode("utf-8")


def decode_text(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("utf-8", errors="replace")


def layout(dtype: np.dtype) -> list[tuple[str, str, int]]:
    """(name, numpy type string, byte offset) of every field: the layout a header stores."""
    fields = dtype.fields
    assert fields is not None
    return [(n, fields[n][0].str, int(fields[n][1])) for n in dtype.names or ()]
