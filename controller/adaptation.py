"""Adaptation policy: the processed subtask (or the drill's progress) chooses m, b and alpha;
a ramp carries each parameter there. The classifier only chooses; the loop ramps.

Batched like the controllers: row i follows condition i, arrays have shape (B,).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.conditions import PARAMETERS, RAMPS, Condition
from controller.xp import VECTOR, Namespace, Value

_LINEAR, _PARABOLIC, _MINJERK = (RAMPS.index(r) for r in ("linear", "parabolic", "minimum-jerk"))
PARABOLIC_BLEND = 0.25
"""Fraction of the ramp spent accelerating (and as much decelerating) in the parabolic blend."""


def ramp_shape(s: Value, shape: Value, xp: Namespace = VECTOR) -> Value:
    """Progress 0..1 along a ramp at normalised time s in [0, 1], per row's shape code.

    linear: s (the paper); parabolic: linear segment with parabolic blends (constant
    acceleration over the first and last PARABOLIC_BLEND of the ramp); minimum-jerk:
    10 s^3 - 15 s^4 + 6 s^5 (zero velocity and acceleration at both ends).
    """
    q = PARABOLIC_BLEND
    k = 1.0 / (2.0 * q * (1.0 - q))
    parabolic = xp.where(
        s < q, k * s * s, xp.where(s > 1.0 - q, 1.0 - k * (1.0 - s) ** 2, (s - q / 2) / (1 - q))
    )
    minjerk = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
    return xp.where(shape == _LINEAR, s, xp.where(shape == _PARABOLIC, parabolic, minjerk))


class Ramp:
    """Per-row smoother: when a row's target changes, its value moves from where it is to the
    new target over `duration_s` (0 = at once), following the row's ramp shape.

    Values are (B,) (VECTOR) or one row's scalar (SCALAR). Rows whose target did not change
    cost nothing; the end of a ramp is the target exactly.
    """

    def __init__(
        self,
        initial: np.ndarray,
        duration_s: np.ndarray,
        shape: np.ndarray,
        rate_hz: float,
        xp: Namespace = VECTOR,
    ) -> None:
        self.xp = xp
        self.rate_hz = rate_hz
        steps = np.maximum(np.round(np.array(duration_s, dtype=float) * rate_hz), 0.0)
        self.value: Value = xp.of(np.asarray(initial, dtype=float))
        self.target: Value = xp.of(np.asarray(initial, dtype=float))
        self._start: Value = xp.of(np.asarray(initial, dtype=float))
        self._steps: Value = xp.of(steps)
        self._k: Value = xp.of(steps)  # cycles into the ramp (== steps: finished)
        self._shape: Value = xp.of(np.asarray(shape), dtype=np.int64)
        self._linear = self._all_linear()
        self._moving = False  # some row is mid-ramp

    def _all_linear(self) -> bool:
        return bool(np.all(np.asarray(self._shape) == _LINEAR))

    def step(self, target: Value) -> Value:
        xp = self.xp
        new = target != self.target
        if xp.any(new):
            self._start = xp.where(new, self.value, self._start)
            self.target = xp.where(new, target, self.target)
            self._k = xp.where(new, 0.0, self._k)
            self._moving = True
        if self._moving:
            steps = self._steps
            k = xp.minimum(self._k + 1.0, steps)
            self._k = k
            done = k >= steps
            s = xp.where(done, 1.0, k / xp.maximum(steps, 1.0))
            frac = s if self._linear else ramp_shape(s, self._shape, xp)
            ramped = self._start + (self.target - self._start) * frac
            self.value = xp.where(done, self.target, ramped)
            self._moving = not xp.all(done)
        return self.value

    def configure(self, row: int, steps: float, shape: int) -> None:
        """Row's ramp length (cycles) and shape code, for its next trial."""
        self._steps = self.xp.put(self._steps, row, float(max(round(steps), 0)))
        self._shape = self.xp.put(self._shape, row, shape)
        self._linear = self._all_linear()

    def reset(self, rows: np.ndarray, value: np.ndarray) -> None:
        xp = self.xp
        for r, v in zip(np.atleast_1d(rows), np.atleast_1d(value), strict=True):
            r, v = int(r), float(v)
            self.value = xp.put(self.value, r, v)
            self.target = xp.put(self.target, r, v)
            self._start = xp.put(self._start, r, v)
            self._k = xp.put(self._k, r, xp.get(self._steps, r))


class AdaptationPolicy:
    """Targets for (m, b, alpha) from each row's condition, ramped.

    subtask/fixed rows: target = table[processed label]; distance rows: target = linear blend
    between the start and contact values by progress = (x - x_start) / (x_surface - x_start),
    clipped to [0, 1], followed at once (the position already changes smoothly).

    Fallback (the subtask source is invalid): the loop passes CONTACT as the label, which moves
    subtask rows to their Contact values over t_w; distance rows blend toward their contact
    values over their t_w_s (progress -> 1 with a ramped weight) and back when it ends.
    """

    def __init__(
        self, conditions: Sequence[Condition], rate_hz: float, xp: Namespace = VECTOR
    ) -> None:
        n = len(conditions)
        self.xp = xp
        self.rate_hz = rate_hz
        self.conditions = list(conditions)
        self._tables = np.zeros((3, n, 3))  # parameter (m, b, alpha), row, label
        self._pairs = np.zeros((3, n, 2))  # parameter, row, (start, contact)
        self._is_distance = np.zeros(n, dtype=bool)
        self._duration = np.zeros(n)
        self._shape = np.zeros(n, dtype=np.int64)
        self._initial = np.zeros((n, 3))
        self._fallback_s = np.zeros(n)
        for r, c in enumerate(self.conditions):
            self._load(r, c)
        self._publish_tables()
        self.ramps = [
            Ramp(self._initial[:, i], self._duration, self._shape, rate_hz, xp) for i in range(3)
        ]
        # distance rows: weight 0..1 pulling progress to 1 while the source is invalid
        self._override = Ramp(np.zeros(n), self._fallback_s, self._shape, rate_hz, xp)
        self._override_on = False
        self._rows = np.arange(n)
        self.x_start: Value = xp.full(n, 0.0)
        self.x_surface: Value = xp.full(n, np.nan)
        self._inv_span: Value = xp.full(n, 0.0)  # 1 / (x_surface - x_start), 0 where unknown

    def _load(self, row: int, c: Condition) -> None:
        self.conditions[row] = c
        distance = c.schedule == "distance"
        self._is_distance[row] = distance
        for i, p in enumerate(PARAMETERS):
            vals = c.values(p)
            self._tables[i, row] = (vals[0], vals[0], vals[1]) if distance else vals
            self._pairs[i, row] = vals if distance else vals[:2]
        self._duration[row] = c.t_w_s if c.schedule == "subtask" else 0.0
        self._fallback_s[row] = c.t_w_s if distance else 0.0
        self._shape[row] = RAMPS.index(c.ramp)
        self._initial[row] = c.initial

    def _publish_tables(self) -> None:
        """The per-row tables in the namespace's form (arrays, or the one row's tuples)."""
        self.distance = bool(self._is_distance.any())  # some row follows a distance schedule
        self._table: list[Any]
        self._p0: list[Any]
        self._p1: list[Any]
        if self.xp.scalar:
            self._table = [tuple(float(v) for v in t[0]) for t in self._tables]
            self._p0 = [float(pp[0, 0]) for pp in self._pairs]
            self._p1 = [float(pp[0, 1]) for pp in self._pairs]
            self._distance_rows: Value = bool(self._is_distance[0])
        else:
            self._table = list(self._tables)
            self._p0 = [pp[:, 0].copy() for pp in self._pairs]
            self._p1 = [pp[:, 1].copy() for pp in self._pairs]
            self._distance_rows = self._is_distance.copy()

    def set_condition(self, row: int, condition: Condition) -> None:
        """Row `row` runs `condition` from its next trial on (`start_trial`)."""
        self._load(row, condition)
        self._publish_tables()
        for ramp in self.ramps:
            ramp.configure(row, self._duration[row] * self.rate_hz, self._shape[row])
        self._override.configure(row, self._fallback_s[row] * self.rate_hz, self._shape[row])

    def start_trial(self, rows: np.ndarray, x_start: np.ndarray, x_surface: np.ndarray) -> None:
        """Rows begin a trial at x_start with the workpiece surface at x_surface (NaN unknown)."""
        xp = self.xp
        rows = np.atleast_1d(rows)
        for r, x0, xs in zip(rows, np.atleast_1d(x_start), np.atleast_1d(x_surface), strict=True):
            r, span = int(r), float(xs) - float(x0)
            self.x_start = xp.put(self.x_start, r, float(x0))
            self.x_surface = xp.put(self.x_surface, r, float(xs))
            known = np.isfinite(span) and abs(span) > 1e-9
            self._inv_span = xp.put(self._inv_span, r, 1.0 / span if known else 0.0)
        for i, ramp in enumerate(self.ramps):
            ramp.reset(rows, self._initial[rows, i])
        self._override.reset(rows, np.zeros(rows.size))
        self._override_on = bool(np.any(np.asarray(self._override.value) != 0))

    def progress(self, x: Value) -> Value:
        """Drill progress 0..1 from start to surface (0 where the surface is unknown)."""
        xp = self.xp
        frac = (xp.where(xp.isfinite(x), x, 0.0) - self.x_start) * self._inv_span
        return xp.minimum(xp.maximum(frac, 0.0), 1.0)

    def step(
        self, label: Value, x: Value, fallback: Value | None = None
    ) -> tuple[Value, Value, Value]:
        """(m, b, alpha), each (B,), for this cycle's processed label (codes) and position;
        `fallback` (B,) bool marks rows whose subtask source is invalid."""
        xp = self.xp
        lab = xp.minimum(xp.maximum(label, 0), 2)
        frac = None
        if self.distance:
            frac = self.progress(x)
            if fallback is not None and (self._override_on or xp.any(fallback)):
                weight = self._override.step(xp.where(fallback, 1.0, 0.0))
                self._override_on = xp.any(weight != 0.0)
                frac = frac + (1.0 - frac) * weight
        out = []
        for i, ramp in enumerate(self.ramps):
            target = xp.lookup(self._table[i], lab, self._rows)
            if frac is not None:
                blend = self._p0[i] + (self._p1[i] - self._p0[i]) * frac
                target = xp.where(self._distance_rows, blend, target)
            out.append(ramp.step(target))
        return out[0], out[1], out[2]
