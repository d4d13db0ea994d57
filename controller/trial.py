"""Trial lifecycle in the controller, batched over rows:

    none -> homing -> armed (START) -> driving -> contact (depth progress)
         -> target (RETRACT) -> retracted -> done,   with aborted and faulted exits.

Driving and Contact follow the processed label. Depth is measured from the calibrated surface
position when known, else from where Contact was detected. The trial ends when the bit is
back out of the material by a margin after reaching the target (then a short rest), on
command, or on a timeout (aborted, reason "timeout").
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING
from controller.wire import PHASE as P
from controller.wire import TrialPhase
from controller.wire.commands import TARGET_DEPTH_MAX_M, TARGET_DEPTH_MIN_M
from controller.xp import VECTOR, Bits, Namespace, Value


@dataclass(frozen=True)
class TrialSettings:
    target_depth_m: float = 0.005
    retract_margin_m: float = 0.003  # bit this far back out of the surface = retracted
    rest_s: float = 0.5  # retracted -> done
    timeout_s: float = 90.0  # armed for longer than this -> aborted
    home_x_m: float = 0.0
    home_tolerance_m: float = 0.002
    home_speed_mps: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value):
                raise InputError(f"trial setting {f.name} must be finite, got {value!r}")
            if f.name != "home_x_m" and value <= 0:
                raise InputError(f"trial setting {f.name} must be > 0, got {value!r}")
        depth = self.target_depth_m
        if depth > TARGET_DEPTH_MAX_M:
            raise InputError(f"target depth {depth} m is beyond {TARGET_DEPTH_MAX_M * 1e3:g} mm")
        if depth < TARGET_DEPTH_MIN_M:
            raise InputError(f"target depth {depth} m is below {TARGET_DEPTH_MIN_M * 1e3:g} mm")


_NO_LABEL = 127
_EMPTY = np.zeros(0, dtype=np.int64)


class TrialLifecycle:
    """Phase per row plus the depth measurement. `step` returns rows whose phase changed.

    Each cycle costs a handful of element-wise operations to find the rows whose phase is due
    to change; only those rows run the (scalar) transition rules. Values are (B,) arrays
    (VECTOR) or one row's scalars (SCALAR).
    """

    def __init__(
        self,
        batch: int,
        rate_hz: float,
        settings: TrialSettings | None = None,
        xp: Namespace = VECTOR,
    ) -> None:
        self.xp = xp
        self.batch = batch
        self.settings = settings or TrialSettings()
        self.dt = 1.0 / rate_hz
        self.phase: Bits = xp.full(batch, P.NONE, np.int8)
        self.target_m: Value = xp.full(batch, self.settings.target_depth_m)
        self.surface_m: Value = xp.full(batch, np.nan)  # calibrated surface, NaN = detect
        self.ref_m: Value = xp.full(batch, np.nan)  # depth reference in use
        self.depth_m: Value = xp.full(batch, 0.0)
        self.max_depth_m: Value = xp.full(batch, 0.0)
        self.elapsed_s: Value = xp.full(batch, 0.0)  # since START
        self._rest_s: Value = xp.full(batch, 0.0)
        self.reason = ["" for _ in range(batch)]
        self._zeros: Value = xp.full(batch, 0.0)
        self._sync()

    def _sync(self) -> None:
        """Per-phase masks, recomputed whenever a phase changes."""
        xp, ph = self.xp, self.phase
        self._live = (ph >= P.ARMED) & (ph <= P.RETRACTED)
        self._in_material = (ph >= P.CONTACT) & (ph <= P.TARGET)
        self._homing = ph == P.HOMING
        self._any_homing = xp.any(self._homing)
        self._contact = ph == P.CONTACT
        self._target = ph == P.TARGET
        self._resting = ph == P.RETRACTED
        self._need_label = xp.where(
            ph == P.ARMED, DRIVING, xp.where(ph == P.DRIVING, CONTACT, _NO_LABEL)
        )

    def _rows(self, rows: np.ndarray | slice | int) -> list[int]:
        return [int(r) for r in np.atleast_1d(np.arange(self.batch)[rows])]

    def _set(self, name: str, row: int, value: float | int) -> None:
        setattr(self, name, self.xp.put(getattr(self, name), row, value))

    def arm(
        self,
        rows: np.ndarray,
        surface_m: np.ndarray,
        target_m: np.ndarray | None = None,
        homed: bool = False,
    ) -> None:
        """Start trials: homing first (or straight to START when `homed`)."""
        rows_ = self._rows(rows)
        surfaces = np.broadcast_to(np.asarray(surface_m, dtype=float), (len(rows_),))
        targets = None if target_m is None else np.broadcast_to(target_m, (len(rows_),))
        for i, r in enumerate(rows_):
            self._set("phase", r, P.ARMED if homed else P.HOMING)
            self._set("surface_m", r, float(surfaces[i]))
            self._set("ref_m", r, float(surfaces[i]))
            if targets is not None:
                self._set("target_m", r, float(targets[i]))
            for name in ("depth_m", "max_depth_m", "elapsed_s", "_rest_s"):
                self._set(name, r, 0.0)
            self.reason[r] = ""
        self._sync()

    def finish(self, rows: np.ndarray | slice | int, phase: TrialPhase, reason: str = "") -> None:
        """End running trials in these rows (abort, end, fault) on command."""
        for r in self._rows(rows):
            ph = self.xp.get(self.phase, r)
            if ph != P.NONE and ph < P.DONE:
                self._set("phase", r, int(phase))
                self.reason[r] = reason
        self._sync()

    @property
    def live(self) -> Value:
        """Rows where the participant drives the robot (armed .. retracted)."""
        return self._live

    def homing_command(self, x: Value) -> Value:
        """Velocity toward home for homing rows (P control, speed-limited), else 0."""
        if not self._any_homing:
            return self._zeros
        xp, s = self.xp, self.settings
        v = xp.minimum(xp.maximum((s.home_x_m - x) * 4.0, -s.home_speed_mps), s.home_speed_mps)
        return xp.where(self._homing, v, 0.0)

    def step(self, label: Value, x: Value) -> np.ndarray:
        """Advance phases for this cycle's processed label and position; changed rows."""
        xp, s = self.xp, self.settings
        self.elapsed_s = self.elapsed_s + self._live * self.dt
        self._rest_s = self._rest_s + self._resting * self.dt
        # NaN references (not yet known) compare False and give no depth.
        depth = xp.where(self._in_material, xp.maximum(x - self.ref_m, 0.0), 0.0)
        self.depth_m = depth
        self.max_depth_m = xp.maximum(self.max_depth_m, depth)
        due = label >= self._need_label
        due = due | (self._contact & (depth >= self.target_m))
        due = due | (self._target & (x <= self.ref_m - s.retract_margin_m))
        due = due | (self._resting & (self._rest_s >= s.rest_s))
        due = due | (self._live & (self.elapsed_s > s.timeout_s))
        if self._any_homing:
            due = due | (self._homing & (xp.abs(x - s.home_x_m) <= s.home_tolerance_m))
        if not xp.any(due):
            return _EMPTY
        get = xp.get
        changed = [
            r for r in xp.rows(due) if self._advance(r, int(get(label, r)), float(get(x, r)))
        ]
        if not changed:
            return _EMPTY
        self._sync()
        return np.array(changed, dtype=np.int64)

    def _advance(self, r: int, label: int, xr: float) -> bool:
        """The transition rules for one due row; True if its phase changed."""
        s, get = self.settings, self.xp.get
        before = ph = int(get(self.phase, r))
        ref = float(get(self.ref_m, r))
        if ph == P.HOMING and abs(xr - s.home_x_m) <= s.home_tolerance_m:
            ph = P.ARMED
        if ph == P.ARMED and label >= DRIVING:  # Contact passes through Driving
            ph = P.DRIVING
        if ph == P.DRIVING and label == CONTACT:
            if np.isnan(ref):
                ref = xr
                self._set("ref_m", r, ref)
            ph = P.CONTACT
        if ph == P.CONTACT and get(self.depth_m, r) >= get(self.target_m, r):
            ph = P.TARGET
        if ph == P.TARGET and xr <= ref - s.retract_margin_m:
            ph = P.RETRACTED
            self._set("_rest_s", r, self.dt)  # this cycle is the first of the rest
        if ph == P.RETRACTED and get(self._rest_s, r) >= s.rest_s:
            ph = P.DONE
        if P.ARMED <= ph < P.DONE and get(self.elapsed_s, r) > s.timeout_s:
            ph = P.ABORTED
            self.reason[r] = "timeout"
        if ph == P.CONTACT and before != P.CONTACT:
            self._set("depth_m", r, max(xr - ref, 0.0))
        self._set("phase", r, ph)
        return ph != before
