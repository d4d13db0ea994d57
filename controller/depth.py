"""Where the workpiece surface is and how deep the hole is, from the robot's own sensors.

Per cycle and row (a real robot has no hole to look at):

    F_c = LP[F_h - F_int - m_d a]          the tool-side contact force: what the two sensors
                                            disagree by, less the drill body's inertia (m_d a,
                                            a from the measured velocity), low-passed at
                                            `filter_hz` (spindle vibration, sensor noise)
    surface s: the registered surface_x_m given at arm; else x - F_c / k_reg - v tau at the
               first cycle where F_c > contact_force_n while the tool moves toward the
               workpiece (v >= 0); tau = 1 / (2 pi filter_hz) undoes the filter's lag (the
               true force is about F_c + tau k v). Never from the classifier's verdict (the
               spindle's vibration, larger in the material, is why F_c is filtered first).
    depth = max(x - s - F_p / k_reg, 0)     the tip's depth less the elastic compression of
                                            the workpiece, k_reg its registered contact
                                            stiffness, F_p the contact force low-passed
                                            further (`compression_hz`: the cutting force
                                            fluctuates without the bit moving), or F_c when
                                            larger (a rising force); unregistered
                                            (k_reg = inf): no compensation, depth >= hole.

Values are (B,) arrays (VECTOR) or one row's scalars (SCALAR); see controller.xp.
"""

from __future__ import annotations

import math

import numpy as np

from controller.xp import VECTOR, Mask, Namespace, Value


class DepthEstimator:
    """Contact force, surface and depth per row. `update` once per cycle, `arm` per trial.

    contact_force_n: F_c (N) that means the bit touches; drill_kg: m_d, the mass between the
    two sensors (kg); filter_hz: the low-pass on F_c (Hz); compression_hz: the one on F_p (Hz);
    rate_hz: the loop rate.
    """

    def __init__(
        self,
        batch: int,
        rate_hz: float,
        contact_force_n: float = 3.0,
        drill_kg: float = 1.0,
        filter_hz: float = 10.0,
        compression_hz: float = 2.0,
        xp: Namespace = VECTOR,
    ) -> None:
        self.xp = xp
        self.batch = batch
        self.rate_hz = rate_hz
        self.contact_force_n = contact_force_n
        self.drill_kg = drill_kg
        self._k = 1.0 - math.exp(-2.0 * math.pi * filter_hz / rate_hz)
        self._lag_s = 1.0 / (2.0 * math.pi * filter_hz)
        self._kp = 1.0 - math.exp(-2.0 * math.pi * compression_hz / rate_hz)
        self.press_force_n: Value = xp.full(batch, 0.0)  # F_p, N
        self.force_n: Value = xp.full(batch, 0.0)  # F_c, N
        self.surface_m: Value = xp.full(batch, np.nan)  # NaN until registered or found
        self.known: Mask = xp.full(batch, False, bool)  # the surface is known
        self.registered: Mask = xp.full(batch, False, bool)  # ... given at arm, not found
        self.compliance_mpn: Value = xp.full(batch, 0.0)  # 1 / k_reg, 0 = unregistered
        self.depth_m: Value = xp.full(batch, 0.0)
        self.press_m: Value = xp.full(batch, 0.0)  # the compression compensated, m
        self._v_prev: Value = xp.full(batch, 0.0)

    def arm(self, row: int, surface_m: float, stiffness_npm: float) -> None:
        """A new trial in this row: the registered surface (NaN = find it by contact) and the
        registered contact stiffness (N/m; NaN, 0 or inf = unregistered)."""
        put = self.xp.put
        registered = math.isfinite(stiffness_npm) and stiffness_npm > 0
        self.surface_m = put(self.surface_m, row, float(surface_m))
        self.known = put(self.known, row, math.isfinite(surface_m))
        self.registered = put(self.registered, row, math.isfinite(surface_m))
        compliance = 1.0 / stiffness_npm if registered else 0.0
        self.compliance_mpn = put(self.compliance_mpn, row, compliance)
        self.force_n = put(self.force_n, row, 0.0)
        self.press_force_n = put(self.press_force_n, row, 0.0)
        self.depth_m = put(self.depth_m, row, 0.0)

    def update(self, x: Value, v: Value, f_int: Value, f_h: Value) -> Value:
        """This cycle's depth (B,) in m (0 where the surface is not known yet)."""
        xp = self.xp
        accel = (v - self._v_prev) * self.rate_hz
        self._v_prev = v
        raw = f_h - f_int - self.drill_kg * accel
        # A non-finite sample (a safe stop follows) must not poison the filter for the trial.
        finite = xp.isfinite(raw) & xp.isfinite(x)
        all_finite = xp.all(finite)
        if not all_finite:
            raw = xp.where(finite, raw, self.force_n)
        self.force_n = self.force_n + self._k * (raw - self.force_n)
        self.press_force_n = self.press_force_n + self._kp * (self.force_n - self.press_force_n)
        # The slow estimate's lag must not hide a rising force (an impact): the larger one.
        press = xp.maximum(xp.maximum(self.press_force_n, self.force_n), 0.0) * self.compliance_mpn
        self.press_m = press
        found = xp.invert(self.known) & (self.force_n > self.contact_force_n) & (v >= 0.0)
        if xp.any(found):
            at = x - xp.maximum(self.force_n, 0.0) * self.compliance_mpn - v * self._lag_s
            self.surface_m = xp.where(found, at, self.surface_m)
            self.known = self.known | found
        depth = xp.maximum(x - self.surface_m - press, 0.0)
        if not all_finite:
            depth = xp.where(finite, depth, self.depth_m)
        self.depth_m = xp.where(self.known, depth, 0.0)
        return self.depth_m
