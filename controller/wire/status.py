"""The status document: what `status` answers and what the stream's status block carries
(controller -> server, a few times per second), as typed messages.

Keys and values are those the server and `/api/controller` read; units in the names.
Non-finite measurements (a failed sensor) are null.
"""

from __future__ import annotations

from typing import Literal

import msgspec

from controller.conditions import Condition

Scalar = str | int | float | bool


class TimingStats(msgspec.Struct):
    """The loop's timing over its last `cycles` cycles (us) and totals since start
    (controller.timer.CycleTimer.stats)."""

    rate_hz: float
    cycles: int
    compute_p50_us: float
    compute_p99_us: float
    compute_max_us: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    missed: int  # deadlines missed since start
    missed_fraction: float  # of the cycles since start
    total_cycles: int

    def to_dict(self) -> dict[str, float | int]:
        return msgspec.structs.asdict(self)


class ModelInfo(msgspec.Struct):
    """The classifier model a trial runs (source "model")."""

    path: str
    sha256: str


class SafetyStatus(msgspec.Struct):
    latched: int  # SafetyFlag bits of the latched stop, 0 when none
    flags: list[str]  # their names
    reason: str  # why the first one latched


class RobotStatus(msgspec.Struct):
    driver: str  # the robot URL (sim, udp://HOST:PORT)
    fault: str  # the controller's fault state in words, "" when none
    x_m: float | None  # position along X, m; null before the first state
    v_mps: float | None  # velocity along X, m/s
    f_int_n: float | None  # interaction force F_int after tare, N
    f_h_n: float | None  # human force F_h after tare, N
    link: dict[str, int | float | bool | str] | None  # the driver's link statistics, if any


class SensorsStatus(msgspec.Struct):
    driver: str  # the sensors URL (sim, netft://HOST,HOST)
    bias_n: tuple[float, float]  # tare offsets of (F_int, F_h), N


class ChannelStatus(msgspec.Struct):
    connected: int  # authenticated command-channel connections open now


class TrialLogStatus(msgspec.Struct):
    files: int  # trial files finished
    error: str  # the last write error, "" when none


class ControllerStatus(msgspec.Struct):
    """The controller's state (the `status` command's result)."""

    state: Literal["running", "estop", "faulted"]
    version: str
    rate_hz: float
    cycle: int  # loop cycles since start
    t_s: float  # controller clock, s
    phase: str  # TrialPhase label ("contact")
    trial_id: int  # 0 before the first trial
    condition: str  # the condition's name
    condition_snapshot: Condition  # its canonical snapshot (Condition.to_dict)
    source: str  # subtask source: oracle, rules, model
    model: ModelInfo | None
    label: int  # processed subtask label (controller.subtask codes)
    depth_m: float | None  # drill depth below the surface, m
    target_depth_m: float  # the trial's target depth, m
    safety: SafetyStatus
    robot: RobotStatus
    sensors: SensorsStatus
    loop: TimingStats
    os: dict[str, Scalar]  # what the OS granted (controller.realtime)
    channel: ChannelStatus
    trial_log: TrialLogStatus
    surface_x_m: float | None = None  # the trial's workpiece surface X once known, m
    surface_found: bool = False  # True: found by the contact criterion; False: registered
