"""One control cycle, the same code for a real trial (B = 1) and a batched simulated study:

    observation -> subtask source -> processor -> adaptation -> admittance
                -> depth (controller.depth) -> safety -> lifecycle

`ControlLoop.step` takes this cycle's measurements and returns the velocity command per row;
everything it decided along the way stays readable on the object (probs, raw, label, m, b,
alpha, v_adm, v_ref, flags, phase, depth) for the record.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from controller.adaptation import AdaptationPolicy
from controller.admittance import DEFAULT_MEMORY_S, FractionalOrderAdmittance, check_rate
from controller.conditions import ALPHA_MAX, PARAMETER_MIN, Condition
from controller.errors import InputError
from controller.processor import HOLD_S, SubtaskProcessor
from controller.safety import Safety, SafetyLimits
from controller.sources import Observation, SubtaskSource
from controller.subtask import CONTACT, IDLE, N_CLASSES
from controller.trial import TrialLifecycle, TrialSettings
from controller.wire import SafetyFlag, TrialPhase
from controller.xp import Bits, Value, namespace

_FALLBACK = int(SafetyFlag.SOURCE_FALLBACK)
_BAD_PARAM = int(SafetyFlag.PARAMETER_INVALID)


@dataclass(frozen=True)
class LoopSettings:
    """What a station may tune in the loop (the paper's values by default)."""

    vote_s: float = 0.06  # voting buffer: 30 cycles at 500 Hz
    hold_s: float = HOLD_S  # secondary buffer
    memory_s: float = DEFAULT_MEMORY_S  # FOAC memory
    force_deadband_n: float = 0.3  # while Idle, |F_int| below this moves nothing (sensor bias)

    def __post_init__(self) -> None:
        for name in ("vote_s", "hold_s", "memory_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise InputError(f"loop setting {name} must be > 0 s, got {value!r}")
        if not (np.isfinite(self.force_deadband_n) and 0.0 <= self.force_deadband_n <= 5.0):
            raise InputError(f"force deadband must be 0-5 N, got {self.force_deadband_n!r}")


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 500.0
    settings: LoopSettings = field(default_factory=LoopSettings)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    trial: TrialSettings = field(default_factory=TrialSettings)

    def __post_init__(self) -> None:
        check_rate(self.rate_hz)


class ControlLoop:
    """The whole chain for B rows; row i runs conditions[i] with its own state.

    `scalar=True` (B = 1, the real-time loop) runs every component on Python scalars
    (controller.xp.SCALAR): the same code, about 20 times fewer microseconds per cycle.
    Then every per-row value below (label, m, v_ref, flags, phase, ...) is a scalar.
    """

    def __init__(
        self,
        config: LoopConfig,
        conditions: Sequence[Condition],
        source: SubtaskSource,
        scalar: bool = False,
    ) -> None:
        self.config = config
        b = len(conditions)
        self.batch = b
        self.xp = xp = namespace(b, scalar)
        rate = config.rate_hz
        self.source = source
        tuning = config.settings
        self._deadband_n = tuning.force_deadband_n
        self.processor = SubtaskProcessor.for_rate(b, rate, tuning.vote_s, tuning.hold_s, xp)
        self.adaptation = AdaptationPolicy(conditions, rate, xp)
        self.admittance = FractionalOrderAdmittance(b, rate, memory_s=tuning.memory_s, xp=xp)
        self._foac = np.array([c.controller == "foac" for c in conditions])
        self.admittance.set_fractional(self._foac)
        self.safety = Safety(b, rate, config.limits, xp)
        self.lifecycle = TrialLifecycle(b, rate, config.trial, xp)
        self.raw: Value = xp.full(b, -1, np.int8)
        self.m: Value = xp.of([c.initial[0] for c in conditions])
        self.b: Value = xp.of([c.initial[1] for c in conditions])
        self.alpha: Value = xp.of([c.initial[2] for c in conditions])
        self.v_adm: Value = xp.full(b, 0.0)
        self.source_errors = 0
        self.changed = np.zeros(0, dtype=np.int64)  # rows whose phase changed this cycle

    @property
    def probs(self) -> np.ndarray:
        """Class probabilities, (B, 3) (the source's own array)."""
        return self.source.probs

    @property
    def label(self) -> Bits:
        return self.processor.label

    @property
    def v_ref(self) -> Value:
        return self.safety.v_ref

    @property
    def flags(self) -> Bits:
        return self.safety.flags

    @property
    def phase(self) -> Bits:
        return self.lifecycle.phase

    @property
    def depth(self) -> Value:
        return self.lifecycle.depth_m

    def trial_running(self, row: int = 0) -> bool:
        """Whether the row's trial is running, homing included (TrialPhase.running)."""
        return TrialPhase(int(self.xp.get(self.lifecycle.phase, row))).running

    def start_trials(
        self,
        rows: np.ndarray,
        x_m: np.ndarray,
        surface_m: np.ndarray,
        target_m: np.ndarray | None = None,
        conditions: Sequence[Condition] | None = None,
        homed: bool = False,
        stiffness_npm: np.ndarray | None = None,
    ) -> None:
        """Arm trials in these rows: fresh processor, source, controller and observer state.
        surface_m: registered surface (NaN: found by contact); stiffness_npm: the workpiece's
        registered contact stiffness, N/m (None/NaN: unregistered)."""
        rows = np.atleast_1d(rows)
        if conditions is not None:
            for r, cond in zip(rows, conditions, strict=True):
                self.adaptation.set_condition(int(r), cond)
                self._foac[r] = cond.controller == "foac"
            self.admittance.set_fractional(self._foac)
        self.processor.reset(rows)
        self.source.reset(rows)
        self.admittance.reset(rows)
        self.safety.reset_energy(rows)
        self.adaptation.start_trial(rows, x_m, surface_m)
        self.lifecycle.arm(rows, surface_m, target_m, homed=homed, stiffness_npm=stiffness_npm)

    def warm(self) -> None:
        """Cache warming before the next cycle (controller.timer): the source's dry run.
        Changes no output; a failing source is counted (`source_errors`), never raised."""
        try:
            self.source.warm()
        except Exception:  # the same rule as in step: the loop goes on
            self.source_errors += 1

    def _source_output(self) -> tuple[Value, Value]:
        """(raw label, valid) from the source; invalid for a non-finite or unknown output."""
        src = self.source
        if self.xp.scalar:
            code = int(src.raw[0])
            p = src.probs[0]
            finite = math.isfinite(float(p[0]) + float(p[1]) + float(p[2]))
            return code, bool(src.valid[0]) and finite and 0 <= code < N_CLASSES
        raw = src.raw
        valid = src.valid & np.isfinite(src.probs).all(axis=1)
        return raw, valid & (raw >= 0) & (raw < N_CLASSES)  # a bad code would index the votes

    def step(self, obs: Observation) -> Value:
        """This cycle's velocity command (B,), m/s."""
        xp = self.xp
        try:
            self.source.update(obs)
            raw, valid = self._source_output()
        except Exception:  # a broken source, whatever it raises, must not stop the loop
            self.source_errors += 1
            raw, valid = self.raw, xp.full(self.batch, False, bool)
        self.raw = xp.where(valid, raw, -1)
        label = self.processor.step(self.raw)
        fallback = xp.invert(valid)
        any_fallback = xp.any(fallback)
        adapt_label = xp.where(fallback, CONTACT, label) if any_fallback else label
        m, b, alpha = self.adaptation.step(adapt_label, obs.x_m, fallback)
        # Defence in depth, on the bounds conditions are parsed with; False for NaN too, and
        # m + b = inf would turn the admittance output into NaN
        ok = (
            (xp.minimum(xp.minimum(m, b), alpha) > PARAMETER_MIN)
            & (alpha <= ALPHA_MAX)
            & (m + b < np.inf)
        )
        all_ok = xp.all(ok)
        if not all_ok:
            m, b, alpha = (
                xp.where(ok, new, old)
                for new, old in ((m, self.m), (b, self.b), (alpha, self.alpha))
            )
        self.m, self.b, self.alpha = m, b, alpha
        active = self.lifecycle.live
        # A small deadband keeps the residual sensor bias from creeping the robot while Idle;
        # above it the force is shifted by the band so the response stays continuous. Only
        # while Idle: in Driving and Contact the loop stays linear (a deadband there would hide
        # small contact oscillations and move the stability threshold, docs/stability.md).
        f = obs.f_int_n
        d = self._deadband_n
        if d > 0:
            d = xp.where(adapt_label == IDLE, d, 0.0)
            f_adm = xp.where(xp.abs(f) > d, f - xp.copysign(d, f), 0.0)
        else:
            f_adm = f
        v_adm = self.admittance.step(f_adm, m, b, alpha)
        self.v_adm = xp.where(active, v_adm, self.lifecycle.homing_command(obs.x_m))
        # Depth from the sensors (never from the label), so the safety layer can hold the limit.
        self.lifecycle.measure(obs.x_m, obs.v_mps, obs.f_int_n, obs.f_h_n)
        v_ref = self.safety.step(
            self.v_adm, obs.x_m, obs.v_mps, obs.f_int_n, obs.f_h_n, self.lifecycle.excess_m
        )
        self.admittance.set_last(xp.where(active, v_ref, 0.0))
        if any_fallback:
            self.safety.flags = xp.where(fallback, self.safety.flags | _FALLBACK, self.flags)
        if not all_ok:
            self.safety.flags = xp.where(ok, self.flags, self.flags | _BAD_PARAM)
        self.changed = self.lifecycle.step(label, obs.x_m)
        return v_ref
