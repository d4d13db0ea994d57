"""Safety, inside the loop: the last word on every velocity command.

Per cycle and row, in this order:
1. non-finite input (x, v, F_int, F_h or the admittance output) -> latched safe stop;
2. |F_int| or |F_h| above the force limit -> latched safe stop;
3. latched e-stop or fault -> v_ref = 0 in this very cycle (no ramp);
4. otherwise clamp |v_ref| <= v_max; at the depth limit (the trial's target + margin, from
   the depth estimate of controller.depth) block motion toward the workpiece, and beyond it
   back the tool out in proportion to the excess (a virtual wall: the bit still pressing on
   the hole's floor would go on cutting); limit the change to a_max T per cycle, and block
   motion further out of the workspace [x_min, x_max] (motion back in stays free).
Latched stops end only with `reset` (an explicit operator command); the depth limit is not
latched: it holds while the depth is at or past the limit.

A passivity observer (Hannaford & Ryu) integrates the energy that enters the robot through
the interaction port, E = sum F_int v T; a negative E beyond a small tolerance means the
controller has generated energy: flagged (and reported), not acted on.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, fields

import numpy as np

from controller.conditions import Condition
from controller.errors import InputError
from controller.subtask import NAMES as SUBTASKS
from controller.wire import STOPPING_FLAGS, SafetyFlag
from controller.xp import VECTOR, Bits, Mask, Namespace, Value

_STOP = int(STOPPING_FLAGS)
_VELOCITY = int(SafetyFlag.VELOCITY_LIMIT)
_ACCELERATION = int(SafetyFlag.ACCELERATION_LIMIT)
_WORKSPACE = int(SafetyFlag.WORKSPACE)
_PASSIVITY = int(SafetyFlag.PASSIVITY)
_DEPTH = int(SafetyFlag.DEPTH_LIMIT)


@dataclass(frozen=True)
class SafetyLimits:
    """Limits enforced on the command (robot frame, drilling axis X)."""

    v_max_mps: float = 0.3
    a_max_mps2: float = 4.0
    f_max_n: float = 150.0
    x_min_m: float = -0.05
    x_max_m: float = 0.45
    passivity_tolerance_j: float = 0.05
    depth_wall_per_s: float = 200.0  # beyond the depth limit: back out at this x the excess
    # The physical range of what a trial may be armed with (protocols and arms outside it are
    # refused): admittance mass, damping, fractional order, ramp time and target depth.
    m_min: float = 1.0
    m_max: float = 500.0
    b_min_nspm: float = 10.0
    b_max_nspm: float = 10_000.0
    alpha_min: float = 0.5
    alpha_max: float = 1.0
    t_w_max_s: float = 5.0
    depth_min_m: float = 0.0005
    depth_max_m: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value):
                raise InputError(f"safety limit {f.name} must be finite, got {value!r}")
        names = (
            "v_max_mps",
            "a_max_mps2",
            "f_max_n",
            "passivity_tolerance_j",
            "depth_wall_per_s",
            "m_min",
            "b_min_nspm",
            "alpha_min",
            "t_w_max_s",
        )
        for name in names:
            if getattr(self, name) <= 0:
                raise InputError(f"safety limit {name} must be > 0, got {getattr(self, name)!r}")
        if self.x_min_m >= self.x_max_m:
            raise InputError(
                f"safety workspace needs x_min_m < x_max_m, got {self.x_min_m} >= {self.x_max_m}"
            )
        for low, high in (("m_min", "m_max"), ("b_min_nspm", "b_max_nspm")):
            if getattr(self, low) > getattr(self, high):
                raise InputError(f"safety limits need {low} <= {high}")
        if not self.alpha_min <= self.alpha_max <= 1.0:
            raise InputError("safety limits need alpha_min <= alpha_max <= 1")
        if not 0.0005 <= self.depth_min_m <= self.depth_max_m <= 0.05:
            raise InputError("safety limits need 0.0005 <= depth_min_m <= depth_max_m <= 0.05 m")

    def bounds(self) -> dict[str, tuple[float, float]]:
        """Parameter -> (lowest, highest) a trial may be armed with."""
        return {
            "m": (self.m_min, self.m_max),
            "b": (self.b_min_nspm, self.b_max_nspm),
            "alpha": (self.alpha_min, self.alpha_max),
            "t_w_s": (0.0, self.t_w_max_s),
            "target_depth_m": (self.depth_min_m, self.depth_max_m),
        }

    def check_condition(
        self, condition: Condition, target_depth_m: float | None = None, where: str = "condition"
    ) -> None:
        """InputError naming the field unless every value of the condition (each of its
        schedule's m, b, alpha and its t_w) and the target depth lie within the bounds."""
        bounds = self.bounds()
        values: list[tuple[str, float]] = []
        keys = ("start", "contact") if condition.schedule == "distance" else SUBTASKS
        for name in ("m", "b", "alpha"):
            table = condition.values(name)
            if len(set(table)) == 1:
                values.append((name, table[0]))
            else:
                values += [(f"{name}.{key}", v) for key, v in zip(keys, table, strict=True)]
        values.append(("t_w_s", condition.t_w_s))
        if target_depth_m is not None:
            values.append(("target_depth_m", target_depth_m))
        for field, value in values:
            low, high = bounds[field.partition(".")[0]]
            if not low <= value <= high:
                key = "target_depth_m" if field == "target_depth_m" else f"{where}.{field}"
                raise InputError(
                    f"{key}: {value:g} is outside the station's bounds {low:g} .. {high:g} "
                    "(safety settings)"
                )


class Safety:
    """Batched safety layer; `flags` (B,) holds this cycle's SafetyFlag bits per row.

    With `xp=SCALAR` (one row, the real-time loop) every value is a Python scalar.
    """

    def __init__(
        self,
        batch: int,
        rate_hz: float,
        limits: SafetyLimits | None = None,
        xp: Namespace = VECTOR,
    ) -> None:
        self.xp = xp
        self.limits = limits or SafetyLimits()
        self.dt = 1.0 / rate_hz
        self.batch = batch
        self.latched: Bits = xp.full(batch, 0, np.uint32)  # latched stop reasons (SafetyFlag)
        self.flags: Bits = xp.full(batch, 0, np.uint32)  # this cycle's SafetyFlag bits
        self.v_ref: Value = xp.full(batch, 0.0)
        self.energy_j: Value = xp.full(batch, 0.0)
        self.reasons: list[str] = ["" for _ in range(batch)]
        self._writing = threading.Lock()  # latch / reset from the loop and the channel thread

    def _rows(self, rows: np.ndarray | slice | int) -> list[int]:
        return [int(r) for r in np.atleast_1d(np.arange(self.batch)[rows])]

    def _latched_copy(self) -> Bits:
        """A copy of `latched` to change and then assign whole: `step` reads the reference
        once per cycle, so a latch from the channel thread never changes the state a command
        is being computed from (copy on write; the writers hold `_writing`)."""
        latched = self.latched
        return latched if self.xp.scalar else latched.copy()  # type: ignore[union-attr]

    def _latch(self, rows: np.ndarray | slice | int, flag: int, reason: str) -> None:
        with self._writing:
            latched = self._latched_copy()
            for r in self._rows(rows):
                latched = self.xp.put(latched, r, self.xp.get(latched, r) | flag)
                self.reasons[r] = reason
            self.latched = latched

    def estop(self, rows: np.ndarray | slice | int = slice(None), reason: str = "e-stop") -> None:
        """Latch an emergency stop: v_ref is 0 from the next `step` until `reset`."""
        self._latch(rows, int(SafetyFlag.ESTOP), reason)

    def fault(self, rows: np.ndarray | slice | int, flag: SafetyFlag, reason: str) -> None:
        """Latch a fault stop from outside the loop (robot fault, lost link)."""
        self._latch(rows, int(flag), reason)

    def reset(self, rows: np.ndarray | slice | int = slice(None)) -> None:
        """Clear latched stops (explicit operator command)."""
        with self._writing:
            latched = self._latched_copy()
            for r in self._rows(rows):
                latched = self.xp.put(latched, r, 0)
                self.v_ref = self.xp.put(self.v_ref, r, 0.0)
            self.latched = latched

    def reset_energy(self, rows: np.ndarray | slice | int = slice(None)) -> None:
        for r in self._rows(rows):
            self.energy_j = self.xp.put(self.energy_j, r, 0.0)

    def step(
        self,
        v_adm: Value,
        x: Value,
        v: Value,
        f_int: Value,
        f_h: Value,
        depth_excess_m: Value | None = None,
    ) -> Value:
        """The command to send, (B,) m/s, given the admittance output and this cycle's state;
        depth_excess_m: depth - depth limit (m, >= 0 at or past the limit; None: no limit)."""
        xp, lim = self.xp, self.limits
        finite = xp.isfinite(v_adm) & xp.isfinite(x) & xp.isfinite(v)
        finite = finite & xp.isfinite(f_int) & xp.isfinite(f_h)
        # NaN compares False (no warning): only finite forces can trip the force limit.
        over = xp.maximum(xp.abs(f_int), xp.abs(f_h)) > lim.f_max_n
        if not xp.all(finite) or xp.any(over):
            self._trip(finite, over)
        # Read once: the channel thread may latch an e-stop while this runs; the command and
        # the flags recorded with it must come from the same latched state (it then acts
        # from the next step).
        latched = self.latched
        cmd = xp.where(finite, v_adm, 0.0)
        vmax = lim.v_max_mps
        clamped = xp.abs(cmd) > vmax
        cmd = xp.minimum(xp.maximum(cmd, -vmax), vmax)
        deep: Mask = False
        if depth_excess_m is not None:
            deep = depth_excess_m >= 0.0
            if xp.any(deep):
                wall = xp.maximum(-lim.depth_wall_per_s * depth_excess_m, -vmax)
                cmd = xp.where(deep, xp.minimum(cmd, wall), cmd)
        dv = lim.a_max_mps2 * self.dt
        lo, hi = self.v_ref - dv, self.v_ref + dv
        limited = (cmd < lo) | (cmd > hi)
        cmd = xp.minimum(xp.maximum(cmd, lo), hi)
        out = ((x >= lim.x_max_m) & (cmd > 0)) | ((x <= lim.x_min_m) & (cmd < 0))
        stopped = (latched & _STOP) != 0
        self.v_ref = xp.where(out | stopped, 0.0, cmd)
        # Energy into the port; non-finite rows add nothing (and raise no warning).
        self.energy_j = (
            self.energy_j + xp.where(finite, f_int, 0.0) * xp.where(finite, v, 0.0) * self.dt
        )
        self.flags = (
            latched
            | clamped * _VELOCITY
            | limited * _ACCELERATION
            | out * _WORKSPACE
            | deep * _DEPTH
            | (self.energy_j < -lim.passivity_tolerance_j) * _PASSIVITY
        )
        return self.v_ref

    def _trip(self, finite: Value, over: Value) -> None:
        """Latch safe stops for non-finite inputs and forces over the limit (rare path)."""
        xp = self.xp
        for r in xp.rows(xp.invert(finite)):
            self._latch(r, int(SafetyFlag.NONFINITE), "non-finite input")
        for r in xp.rows(over):
            self._latch(r, int(SafetyFlag.FORCE_LIMIT), f"force above {self.limits.f_max_n:g} N")
