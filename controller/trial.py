"""Trial lifecycle in the controller, batched over rows:

    none -> homing -> armed (START) -> driving -> contact (depth progress)
         -> target (RETRACT) -> retracted -> done,   with aborted and faulted exits.

Driving and Contact follow the processed label. Depth comes from physics, never from the
label (controller.depth): from the registered surface position when given at arm, else from
where the tool-side contact force first showed the bit touching, less the workpiece's
elastic compression when its contact stiffness is registered. RETRACT (target) shows when
the depth reaches the target in Contact, or, whatever the label, when it reaches the depth
limit (target + `depth_margin_m`; the safety layer then blocks motion further in). The
trial ends when the bit is back out of the material by a margin after reaching the target
(then a short rest), on command, or on a timeout (aborted, reason "timeout").
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from controller.depth import DepthEstimator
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
    depth_margin_m: float = 0.001  # depth limit = target + this: a safety limit in the loop
    contact_force_n: float = 3.0  # tool-side contact force that finds the surface
    drill_kg: float = 1.0  # mass between the two force sensors (station)
    contact_filter_hz: float = 10.0  # low-pass of the contact force estimate
    compression_filter_hz: float = 2.0  # ... and of the force the compression is taken from
    stiffness_tolerance: float = 0.35  # the depth limit assumes k_e up to k_reg (1 + this)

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
        s = self.settings
        self.target_m: Value = xp.full(batch, s.target_depth_m)
        self.limit_m: Value = xp.full(batch, s.target_depth_m + s.depth_margin_m)
        self.surface_m: Value = xp.full(batch, np.nan)  # registered surface, NaN = detect
        self.estimator = DepthEstimator(
            batch,
            rate_hz,
            s.contact_force_n,
            s.drill_kg,
            s.contact_filter_hz,
            s.compression_filter_hz,
            xp,
        )
        self.depth_m: Value = xp.full(batch, 0.0)
        self._tolerance = s.stiffness_tolerance / (1.0 + s.stiffness_tolerance)
        self.excess_m: Value = xp.full(batch, -np.inf)  # depth - limit while live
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
        self._homing = ph == P.HOMING
        self._any_homing = xp.any(self._homing)
        self._contact = ph == P.CONTACT
        self._target = ph == P.TARGET
        self._resting = ph == P.RETRACTED
        self._below_target = (ph >= P.ARMED) & (ph < P.TARGET)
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
        stiffness_npm: np.ndarray | None = None,
    ) -> None:
        """Start trials: homing first (or straight to START when `homed`). surface_m: the
        registered surface (NaN: find it by contact); stiffness_npm: the workpiece's registered
        contact stiffness, N/m (None or NaN: unregistered, no compression compensation)."""
        rows_ = self._rows(rows)
        n = (len(rows_),)
        surfaces = np.broadcast_to(np.asarray(surface_m, dtype=float), n)
        targets = None if target_m is None else np.broadcast_to(target_m, n)
        stiff = np.broadcast_to(np.nan if stiffness_npm is None else stiffness_npm, n)
        margin = self.settings.depth_margin_m
        for i, r in enumerate(rows_):
            self._set("phase", r, P.ARMED if homed else P.HOMING)
            self._set("surface_m", r, float(surfaces[i]))
            self.estimator.arm(r, float(surfaces[i]), float(stiff[i]))
            if targets is not None:
                self._set("target_m", r, float(targets[i]))
            self._set("limit_m", r, float(self.xp.get(self.target_m, r)) + margin)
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

    @property
    def ref_m(self) -> Value:
        """The surface position the depth is measured from (NaN until known), m."""
        return self.estimator.surface_m

    def measure(self, x: Value, v: Value, f_int: Value, f_h: Value) -> Value:
        """This cycle's depth estimate from the sensors (before the safety layer acts on it);
        sets `depth_m`, `max_depth_m` and `excess_m` (depth - limit; -inf when not live)."""
        xp = self.xp
        depth = self.estimator.update(x, v, f_int, f_h)
        self.depth_m = xp.where(self._live, depth, 0.0)
        self.max_depth_m = xp.maximum(self.max_depth_m, self.depth_m)
        # The limit takes the least compression the registration allows (the stiffest
        # workpiece it admits), so an error in k_reg cannot carry the hole past it.
        safe = self.depth_m + self.estimator.press_m * self._tolerance
        self.excess_m = xp.where(self._live, safe - self.limit_m, -np.inf)
        return self.depth_m

    def homing_command(self, x: Value) -> Value:
        """Velocity toward home for homing rows (P control, speed-limited), else 0."""
        if not self._any_homing:
            return self._zeros
        xp, s = self.xp, self.settings
        v = xp.minimum(xp.maximum((s.home_x_m - x) * 4.0, -s.home_speed_mps), s.home_speed_mps)
        return xp.where(self._homing, v, 0.0)

    def step(self, label: Value, x: Value) -> np.ndarray:
        """Advance phases for this cycle's processed label and position (the depth from this
        cycle's `measure`); the rows whose phase changed."""
        xp, s = self.xp, self.settings
        self.elapsed_s = self.elapsed_s + self._live * self.dt
        self._rest_s = self._rest_s + self._resting * self.dt
        depth = self.depth_m
        due = label >= self._need_label
        due = due | (self._contact & (depth >= self.target_m))
        due = due | (self._below_target & (self.excess_m >= 0.0))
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
            ph = P.CONTACT
        if ph == P.CONTACT and get(self.depth_m, r) >= get(self.target_m, r):
            ph = P.TARGET
        if P.ARMED <= ph < P.TARGET and get(self.excess_m, r) >= 0.0:
            ph = P.TARGET  # the depth limit: RETRACT whatever the label says
        if ph == P.TARGET and xr <= ref - s.retract_margin_m:
            ph = P.RETRACTED
            self._set("_rest_s", r, self.dt)  # this cycle is the first of the rest
        if ph == P.RETRACTED and get(self._rest_s, r) >= s.rest_s:
            ph = P.DONE
        if P.ARMED <= ph < P.DONE and get(self.elapsed_s, r) > s.timeout_s:
            ph = P.ABORTED
            self.reason[r] = "timeout"
        self._set("phase", r, ph)
        return ph != before
