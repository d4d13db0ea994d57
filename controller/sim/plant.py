"""The simulated plant, batched over trials: robot, drill and sensors, participant, workpiece.

One degree of freedom along the drilling axis X (positive toward the workpiece), stepped at
`substeps` internal steps per loop cycle. Row i of every array is trial i; rows never
interact, and each row draws its noise from its own generator in fixed-size blocks, so a row
gives bit-for-bit the same result alone or in a batch.

- Robot: velocity loop G(s) = a / (s + a) e^{-tau s}, v_ref held over the cycle (exact
  zero-order-hold discretisation of the lag, delay line of internal steps). Position x from
  the servo, reported through an encoder quantum; v is the backward difference of the
  quantised position at the loop rate.
- Drill (mass m_d) between the interaction sensor (robot side) and the handle sensor:
  F_int = F_h - F_env - m_d a + F_vib, with the motor's unbalance F_vib at the spindle
  frequency (small in air, larger in the material; the motor runs the whole trial unless
  `DrillModel.motor_whole_trial` is off). Sensors add a tare residue and a slow drift of the
  bias, white noise and the quantum of a small 6-axis F/T sensor.
- Participant: F_h = g [F_ff + m_h (a_des - a) + b_h (v_des - v) + k_h (x_des - x)
  + c (v_des - v(t - d)) + 0.6 c (x_des - x(t - d))] + tremor, with grip g rising while the
  hand closes on the handle; the voluntary correction c acts on what the person saw d (the
  visuomotor delay) ago, the arm's own impedance at once. The intended motion (x_des) waits,
  reaches, may rest on the handle (a small resting force), approaches with a minimum-jerk
  profile, may hesitate just short of the surface, presses in, pushes with a personal force
  (the arm stiffened by co-contraction), and pulls out after RETRACT. F_ff is the force the
  person adds to carry the robot along the intended motion (from the damping and inertia
  they expect of the robot in this attempt); pushing, only the arm acts.
- Workpiece: unilateral contact F_env = k_e d + b_e v beyond the cut front, hole deepening at
  kappa (F_env - f_threshold) (see controller.sim.material). Depth is the hole's depth.
- Ground truth (the paper's labelling): Idle until the person's intentional force on the
  handle first exceeds DRIVE_ONSET_N (a hand resting on the handle, its tremor included, is
  still Idle), Driving until the bit touches the surface, Contact afterwards.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from controller.sim.material import Material
from controller.sim.participant import (
    DRIVE_ONSET_N,
    Participant,
    TrialIntent,
    pushing_arm,
)
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import PHASE

# Participant activity codes (internal).
WAIT, REACT, REACH, GRASP, REST, APPROACH, PAUSE, FINAL, CREEP, PUSH, SEEN, RETRACT, HOLD = range(
    13
)
ACTIVITY_NAMES = (
    "wait",
    "react",
    "reach",
    "grasp",
    "rest",
    "approach",
    "pause",
    "final",
    "creep",
    "push",
    "retract-react",
    "retract",
    "hold",
)
CREEP_MPS = 0.005  # final approach ended short of the surface: inch forward until contact
FEEL_N = 1.5  # contact force a participant notices while approaching
PUSH_CREEP_NPS = 3.0  # how much harder people push per second of drilling
_NO_PHASE = 127
# What follows each activity when its time is up (contact and prompts: see Plant._next).
_SCRIPT = {
    REACT: REACH,
    REACH: GRASP,
    GRASP: REST,
    REST: APPROACH,
    APPROACH: PAUSE,
    PAUSE: FINAL,
    FINAL: CREEP,
    PUSH: SEEN,
    SEEN: RETRACT,
    RETRACT: HOLD,
}

NOISE_CHANNELS = 7  # F_int, F_h sensor noise; grasp; tremor; vibration; motor noise; cutting
MOTOR_NOISE_HZ = 2.5  # bandwidth of the force noise of a pushing arm
CUT_NOISE_HZ = 10.0  # bandwidth of the cutting-force fluctuation (chip load, plies, grain)
VOLUNTARY_POSITION_GAIN = 0.6  # 1/s: voluntary position tracking = this x velocity tracking
MAX_VISUOMOTOR_DELAY_S = 0.3  # longest delay the plant's history keeps
FF_ADAPT_PER_S = 3.0  # within a movement: relative change of the expected damping per s
FF_RANGE = (0.3, 3.0)  # ... bounded to this range around the trial's starting expectation
FF_ADAPT_MIN_MPS = 0.01  # ... only while the intended speed is above this


@dataclass(frozen=True)
class RobotModel:
    """The cobot's velocity loop and encoder."""

    bandwidth_rad_s: float = 60.0  # a in G(s) = a/(s+a) e^{-tau s}
    delay_s: float = 0.010  # transport delay; the loop's zero-order hold adds T/2
    encoder_m: float = 2e-7  # Cartesian position quantum along X
    drill_kg: float = 1.0  # drill body between the two sensors


@dataclass(frozen=True)
class SensorModel:
    """Both F/T sensors (ATI Mini45-like)."""

    noise_n: float = 0.05
    quantum_n: float = 1.0 / 16.0
    tare_residue_sd_n: float = 0.15  # bias left after the tare, per trial and sensor
    drift_sd_nps: float = 0.01  # bias drift rate during a trial, per trial and sensor
    handle_vibration: float = 0.2  # fraction of the drill's vibration seen at the handle


@dataclass(frozen=True)
class DrillModel:
    vibration_air_n: float = 0.4
    vibration_cut_n: float = 2.5
    motor_whole_trial: bool = True  # else the motor starts when the person starts driving


@dataclass(frozen=True)
class Scene:
    """One trial's setup: who, what material, where, and the seed of its randomness."""

    participant: Participant
    intent: TrialIntent
    material: Material
    rpm: float
    surface_m: float
    seed: int
    start_x_m: float = 0.0
    surface_registered: bool = True  # the controller is given surface_m at arm
    stiffness_npm: float = float("nan")  # contact stiffness registered for the controller


@dataclass(frozen=True)
class PlantConfig:
    rate_hz: float = 500.0
    substeps: int = 2
    robot: RobotModel = field(default_factory=RobotModel)
    sensors: SensorModel = field(default_factory=SensorModel)
    drill: DrillModel = field(default_factory=DrillModel)
    max_human_force_n: float = 130.0


def _col(values: Sequence[float]) -> np.ndarray:
    return np.array(values, dtype=float)


def _lowpass(cutoff_hz: float, rate_hz: float) -> tuple[float, float]:
    """(k, gain) of y += k (x - y) with unit-variance output for unit white x."""
    k = 1.0 - float(np.exp(-2 * np.pi * cutoff_hz / rate_hz))
    return k, float(np.sqrt((2.0 - k) / k))


def _minjerk(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk position, velocity and acceleration factors at normalised time s."""
    s = np.clip(s, 0.0, 1.0)
    s2 = s * s
    pos = s2 * s * (10.0 + s * (-15.0 + 6.0 * s))
    vel = s2 * (30.0 + s * (-60.0 + 30.0 * s))
    acc = s * (60.0 + s * (-180.0 + 120.0 * s))
    return pos, vel, acc


class Plant:
    """B simulated trials. Call `measure()` then `advance(v_ref, phase)` once per loop cycle."""

    def __init__(self, scenes: Sequence[Scene], config: PlantConfig | None = None) -> None:
        cfg = config or PlantConfig()
        self.config = cfg
        self.scenes = list(scenes)
        n = len(self.scenes)
        self.batch = n
        self.dt_loop = 1.0 / cfg.rate_hz
        self.dt = self.dt_loop / cfg.substeps
        rob = cfg.robot
        self._decay = float(np.exp(-rob.bandwidth_rad_s * self.dt))
        self._delay_steps = max(0, int(round(rob.delay_s / self.dt)))
        sc = self.scenes
        p = [s.participant for s in sc]
        it = [s.intent for s in sc]
        mat = [s.material for s in sc]
        # Per-row constants.
        self.surface_m = _col([s.surface_m for s in sc])
        self.m_h = _col([q.m_h_kg for q in p])
        self.b_h = _col([q.b_h_nspm for q in p])
        self.k_h = _col([q.k_h_npm for q in p])
        arm = [pushing_arm(q, i.push_n * m.push_factor) for q, i, m in zip(p, it, mat, strict=True)]
        self.b_push = _col([a[1] for a in arm])
        self.k_push = _col([a[2] for a in arm])
        self.rest_n = _col([q.rest_n for q in p])
        # Visuomotor delay: the voluntary correction sees x and v this many cycles late.
        self._hist_len = int(np.ceil(MAX_VISUOMOTOR_DELAY_S * cfg.rate_hz)) + 1
        delays = [int(round(q.visuomotor_delay_s * cfg.rate_hz)) for q in p]
        if any(not 0 <= d < self._hist_len for d in delays):
            raise ValueError(f"visuomotor delay must be 0-{MAX_VISUOMOTOR_DELAY_S} s")
        self._delay = np.array(delays, dtype=np.int64)
        self._hist = np.zeros((n, self._hist_len, 3))  # x, v, v_des as seen, per cycle
        self._hist_i = 0
        self._rows = np.arange(n)
        self.tremor_n = _col([q.tremor_n for q in p])
        self.motor_noise = _col([q.motor_noise for q in p])
        self._k_motor, self._g_motor = _lowpass(MOTOR_NOISE_HZ, cfg.rate_hz)
        self._k_cut, self._g_cut = _lowpass(CUT_NOISE_HZ, cfg.rate_hz)
        self._motor = np.zeros(n)
        self._cut = np.zeros(n)
        w = 2 * np.pi * _col([q.tremor_hz for q in p])
        # Tremor: white noise through a resonator at the tremor frequency (Q about 3).
        r = np.exp(-w / (2 * 3.0) * self.dt_loop)
        a1, a2 = 2 * r * np.cos(w * self.dt_loop), -r * r
        self._tr_a1, self._tr_a2 = a1, a2
        # Gain for unit stationary variance of the AR(2) resonator.
        self._tr_gain = np.sqrt((1 + a2) * ((1 - a2) ** 2 - a1**2) / (1 - a2))
        self.k_e = _col([m.k_e_npm for m in mat])
        self.b_e = _col([m.b_e_nspm for m in mat])
        self.f_thr = _col([m.f_threshold_n for m in mat])
        self.kappa = _col([m.cut_rate(s.rpm) for m, s in zip(mat, sc, strict=True)])
        self.cut_noise = _col([m.cut_noise for m in mat])
        self.push_n = _col([q.push_n * m.push_factor for q, m in zip(it, mat, strict=True)])
        self.w_vib = 2 * np.pi * _col([s.rpm / 60.0 for s in sc])
        self._vib_extra = cfg.drill.vibration_cut_n - cfg.drill.vibration_air_n
        self.react_start = _col([q.react_start_s for q in it])
        self.reach = _col([q.reach_s for q in it])
        self.grasp = _col([q.grasp_s for q in it])
        self.rest = _col([q.rest_s for q in it])
        self.grasp_noise = _col([q.grasp_noise_n for q in it])
        self.approach = _col([q.approach_s for q in it])
        self.gap = _col([q.gap_m for q in it])
        self.pause = _col([q.pause_s for q in it])
        self.final = _col([q.final_s for q in it])
        self.press = _col([q.press_m for q in it])
        self.push_rise = _col([q.push_rise_s for q in it])
        self.react_retract = _col([q.react_retract_s for q in it])
        self.retract_m = _col([q.retract_m for q in it])
        self.retract_s = _col([q.retract_s for q in it])
        self.ff = _col([q.ff_nspm for q in it])  # expected damping, adapting within the trial
        self._ff_lo, self._ff_hi = self.ff * FF_RANGE[0], self.ff * FF_RANGE[1]
        self.ff_kg = _col([q.ff_kg for q in p])
        self.track = _col([q.track_nspm for q in p])
        # Randomness: one generator per row, drawn in blocks of one second.
        self._rngs = [np.random.Generator(np.random.PCG64(s.seed)) for s in sc]
        self._block = int(round(cfg.rate_hz))
        self._noise = np.zeros((n, self._block, NOISE_CHANNELS))
        self._k = self._block  # next sample within the block (refill at once)
        sen = cfg.sensors
        bias = np.array([g.standard_normal(2) for g in self._rngs]) * sen.tare_residue_sd_n
        self.bias_int, self.bias_h = bias[:, 0].copy(), bias[:, 1].copy()
        self._vib_phase = _col([g.uniform(0, 2 * np.pi) for g in self._rngs])
        drift = np.array([g.standard_normal(2) for g in self._rngs]) * sen.drift_sd_nps
        self._drift_int = drift[:, 0] * self.dt_loop  # per cycle, N
        self._drift_h = drift[:, 1] * self.dt_loop
        self._motor_on = np.full(n, cfg.drill.motor_whole_trial)
        # State.
        self.t_s = 0.0
        self.x = _col([s.start_x_m for s in sc])
        self.v = np.zeros(n)
        self.a = np.zeros(n)
        self.hole_m = np.zeros(n)  # cut front depth below the surface
        self._cmd = np.zeros((n, self._delay_steps + 1))  # delay line of v_ref
        self._cmd_i = 0
        self.activity = np.full(n, WAIT, dtype=np.int64)
        self._t_act = np.zeros(n)  # time in the current activity
        self._limit = np.full(n, np.inf)  # ... after which the next activity starts
        self._feel = np.full(n, np.inf)  # contact force that ends the activity
        self._want = np.full(n, PHASE.ARMED, dtype=np.int64)  # prompt that ends it
        self._moving = np.zeros(n, dtype=bool)
        self._creep = np.zeros(n, dtype=bool)
        self._pushing = np.zeros(n, dtype=bool)
        self._hold = np.zeros(n, dtype=bool)
        self._grasping = np.zeros(n, dtype=bool)
        self._retracting = np.zeros(n, dtype=bool)
        self._voluntary = np.zeros(n, dtype=bool)
        self._touched = np.zeros(n, dtype=bool)  # the bit has touched the surface
        self._drove = np.zeros(n, dtype=bool)  # the person has started to drive
        self._resting = np.zeros(n, dtype=bool)
        self.f_vol = np.zeros(n)  # the person's intentional force on the handle (no tremor), N
        self._grip_rate = np.zeros(n)
        self.grip = np.zeros(n)
        self.x_des = self.x.copy()
        self.v_des = np.zeros(n)
        self.a_des = np.zeros(n)
        self._from = self.x.copy()  # start of the current intended motion
        self._to = self.x.copy()
        self._dur = np.ones(n)
        self._push_from = np.zeros(n)
        self._tremor = np.zeros((n, 2))
        self.f_h = np.zeros(n)  # true forces, N
        self.f_env = np.zeros(n)
        self.f_int = np.zeros(n)
        self.truth = np.full(n, IDLE, dtype=np.int8)
        self.onset_driving_s = np.full(n, np.nan)
        self.onset_contact_s = np.full(n, np.nan)
        self._x_meas_prev = self._quantise(self.x)
        self.x_meas = self._x_meas_prev.copy()
        self.v_meas = np.zeros(n)

    def place(self, x_m: np.ndarray) -> None:
        """Put the robot (at rest) at x_m before the first cycle: a scene built in advance
        starts where the robot stands when the trial is armed."""
        self.x = np.array(x_m, dtype=float)
        # A robot stopped with the bit in the material (a fault mid-drilling) stands in the
        # hole it drilled: no preload from a fresh surface the bit is already past.
        self.hole_m = np.maximum(self.hole_m, self.x - self.surface_m)
        self.x_des = self.x.copy()
        self._from = self.x.copy()
        self._to = self.x.copy()
        self._x_meas_prev = self._quantise(self.x)
        self.x_meas = self._x_meas_prev.copy()

    # --- measurement -------------------------------------------------------------------
    def _quantise(self, x: np.ndarray) -> np.ndarray:
        q = self.config.robot.encoder_m
        return np.round(x / q) * q

    def _refill(self) -> None:
        for i, g in enumerate(self._rngs):
            self._noise[i] = g.standard_normal((self._block, NOISE_CHANNELS))
        self._k = 0

    def measure(self) -> dict[str, np.ndarray]:
        """This cycle's sensor readings: x_m, v_mps, f_int_n, f_h_n, truth (all (B,))."""
        if self._k >= self._block:
            self._refill()
        z = self._noise[:, self._k]
        sen = self.config.sensors
        q = sen.quantum_n
        f_int = self.f_int + self.bias_int + sen.noise_n * z[:, 0]
        f_h = self.f_h + self.bias_h + sen.noise_n * z[:, 1]
        return {
            "x_m": self.x_meas,
            "v_mps": self.v_meas,
            "f_int_n": np.round(f_int / q) * q,
            "f_h_n": np.round(f_h / q) * q,
            "truth": self.truth,
        }

    # --- participant -------------------------------------------------------------------
    def _enter(self, r: int, activity: int) -> None:
        """Row r starts an activity: what it waits for, and what it intends."""
        self.activity[r] = activity
        self._t_act[r] = 0.0
        limit, feel, want = np.inf, np.inf, _NO_PHASE
        x = float(self.x[r])
        if activity == WAIT:
            want = PHASE.ARMED
        elif activity == REACT:
            limit = self.react_start[r]
        elif activity == REACH:
            limit = self.reach[r]
        elif activity == GRASP:
            limit = self.grasp[r]
            self.x_des[r] = self._from[r] = self._to[r] = x  # the hand meets the handle
            self._grip_rate[r] = 1.0 / self.grasp[r]
        elif activity == REST:
            self.grip[r], self._grip_rate[r] = 1.0, 0.0
            limit = self.rest[r]
        elif activity == APPROACH:
            limit = self._begin_motion(r, self.surface_m[r] - self.gap[r], self.approach[r])
            feel = FEEL_N
        elif activity == PAUSE:
            limit, feel = self.pause[r], FEEL_N
        elif activity == FINAL:
            limit = self._begin_motion(r, self.surface_m[r] + self.press[r], self.final[r])
            feel = FEEL_N
        elif activity == CREEP:
            feel = 0.0
        elif activity == PUSH:
            self._push_from[r] = self.ff[r] * self.v_des[r]
            self.x_des[r] = max(float(self.x_des[r]), x)
            want = PHASE.TARGET
        elif activity == SEEN:
            limit = self.react_retract[r]
        elif activity == RETRACT:
            self.x_des[r] = x
            limit = self._begin_motion(r, x - self.retract_m[r], self.retract_s[r])
        self._limit[r], self._feel[r], self._want[r] = limit, feel, want
        self._moving[r] = activity in (APPROACH, FINAL, RETRACT)
        self._creep[r] = activity == CREEP
        self._pushing[r] = activity in (PUSH, SEEN)
        self._hold[r] = activity == HOLD
        self._grasping[r] = activity == GRASP
        self._resting[r] = activity in (GRASP, REST)
        self._retracting[r] = activity == RETRACT
        self._voluntary[r] = APPROACH <= activity <= CREEP or activity == RETRACT

    def _begin_motion(self, r: int, to: float, duration: float) -> float:
        self._from[r] = self.x_des[r]
        self._to[r] = to
        self._dur[r] = max(duration, 1e-3)
        return float(self._dur[r])

    def _next(self, r: int, phase: int) -> None:
        """Row r's activity is due to change (its time is up, it felt contact, or it saw a
        prompt): the participant's script."""
        act = int(self.activity[r])
        if act == WAIT:
            if phase < PHASE.DONE:
                self._enter(r, REACT)
        elif act in (APPROACH, PAUSE, FINAL, CREEP) and self.f_env[r] > self._feel[r]:
            self._enter(r, PUSH)
        else:
            self._enter(r, _SCRIPT[act])

    def _participant(self, phase: np.ndarray) -> None:
        """Advance what each participant does this cycle (seen phase -> activity)."""
        t = self._t_act
        t += self.dt_loop
        due = (t >= self._limit) | (self.f_env > self._feel) | (phase >= self._want)
        if due.any():
            for r in np.flatnonzero(due):
                self._next(int(r), int(phase[r]))
        self.grip += self._grip_rate * self.dt_loop
        np.minimum(self.grip, 1.0, out=self.grip)
        # Intended motion: minimum jerk while moving, a creep, or re-centring while pushing.
        moving = self._moving
        s = np.where(moving, t / self._dur, 1.0)
        pos, vel, acc = _minjerk(s)
        span = self._to - self._from
        x_des = np.where(moving, self._from + span * pos, self.x_des)
        self.v_des[:] = np.where(moving, span * vel / self._dur, self._creep * CREEP_MPS)
        self.a_des[:] = np.where(moving, span * acc / self._dur**2, 0.0)
        x_des += self._creep * (CREEP_MPS * self.dt_loop)
        # While pushing, the arm's equilibrium slowly re-centres on the hand's position.
        x_des += self._pushing * ((self.x - x_des) * (self.dt_loop / 0.3))
        self.x_des[:] = np.where(self._hold, self.x_des, x_des)

    def _human_force(self, z: np.ndarray) -> np.ndarray:
        t = self._t_act
        cfg = self.config
        pushing = self._pushing
        rise = np.minimum(t / self.push_rise, 1.0)
        # Impatience: while the hole does not get deeper fast, people push a little harder.
        keener = PUSH_CREEP_NPS * np.maximum(t - self.push_rise, 0.0)
        push = self._push_from + (self.push_n - self._push_from) * rise + keener
        release = self._retracting * np.maximum(1.0 - t / 0.25, 0.0)
        seen = (self._hist_i - self._delay) % self._hist_len
        past = self._hist[self._rows, seen]
        x_seen, v_seen, v_meant = past[:, 0], past[:, 1], past[:, 2]
        # Within a movement the person re-scales the expected damping by the speed error seen
        # (too fast: push less), as people adapt their feed-forward within a reach; the motion
        # seen is compared with what was intended when it happened (one delay ago).
        intended = np.abs(v_meant)
        adapting = self._voluntary & (intended > FF_ADAPT_MIN_MPS)
        if adapting.any():
            err = np.where(adapting, (v_meant - v_seen) / np.maximum(intended, 1e-9), 0.0)
            err *= np.sign(v_meant)
            gain = 1.0 + (FF_ADAPT_PER_S * self.dt_loop) * np.clip(err, -1.0, 1.0)
            self.ff = np.minimum(np.maximum(self.ff * gain, self._ff_lo), self._ff_hi)
        carry = self.ff * self.v_des + self.ff_kg * self.a_des
        ff = np.where(pushing, push, carry + release * self.push_n + self._resting * self.rest_n)
        # The arm's own impedance acts at once (stiffer while pushing); the voluntary
        # correction acts on the motion seen one visuomotor delay ago.
        damping = np.where(pushing, self.b_push, self.b_h)
        stiffness = np.where(pushing, self.k_push, self.k_h)
        track = self._voluntary * self.track
        arm = (
            ff
            + self.m_h * (self.a_des - self.a)
            + damping * (self.v_des - self.v)
            + stiffness * (self.x_des - self.x)
            + track * ((self.v_des - v_seen) + VOLUNTARY_POSITION_GAIN * (self.x_des - x_seen))
        )
        tr = self._tremor
        drive = z[:, 3] * self._tr_gain
        new = self._tr_a1 * tr[:, 0] + self._tr_a2 * tr[:, 1] + drive
        tr[:, 1] = tr[:, 0]
        tr[:, 0] = new
        noise = self._grasping * (self.grasp_noise * (0.5 + z[:, 2]))
        self._motor += self._k_motor * (z[:, 5] - self._motor)
        motor = pushing * (self.motor_noise * push * self._g_motor * self._motor)
        self.f_vol = self.grip * arm
        f = self.f_vol + self.grip * (self.tremor_n * new + motor) + noise
        limit = cfg.max_human_force_n
        return np.minimum(np.maximum(f, -limit), limit)

    # --- dynamics ----------------------------------------------------------------------
    def advance(self, v_ref: np.ndarray, phase: np.ndarray) -> None:
        """Integrate one loop cycle with command v_ref (B,); `phase` is what the prompt shows."""
        cfg = self.config
        rob = cfg.robot
        if self._k >= self._block:
            self._refill()
        z = self._noise[:, self._k]
        self._k += 1
        # What the participant sees of the motion: this cycle's start, kept for the delay.
        self._hist_i = (self._hist_i + 1) % self._hist_len
        now = self._hist[:, self._hist_i]
        now[:, 0], now[:, 1], now[:, 2] = self.x, self.v, self.v_des
        self._participant(phase)
        a_bw, decay = rob.bandwidth_rad_s, self._decay
        mod = 1.0 + 0.3 * z[:, 4]
        for _ in range(cfg.substeps):
            # Delay line: the command issued now reaches the servo delay_steps later.
            self._cmd[:, self._cmd_i] = v_ref
            self._cmd_i = (self._cmd_i + 1) % self._cmd.shape[1]
            u = self._cmd[:, self._cmd_i]
            v0 = self.v
            v1 = u + (v0 - u) * decay
            self.x = self.x + u * self.dt + (v0 - u) * (1.0 - decay) / a_bw
            self.a = a_bw * (u - v1)
            self.v = v1
            self.t_s += self.dt
            # Workpiece.
            pen = self.x - (self.surface_m + self.hole_m)
            touching = pen > 0.0
            f_env = np.where(touching, np.maximum(self.k_e * pen + self.b_e * self.v, 0.0), 0.0)
            self.hole_m += self.kappa * np.maximum(f_env - self.f_thr, 0.0) * self.dt
            self.f_env = f_env
            new_contact = touching > self._touched
            if new_contact.any():
                self.onset_contact_s[new_contact] = self.t_s
                self._touched |= new_contact
        self.f_h = self._human_force(z)
        # Driving begins when the intentional force first exceeds the labelling threshold
        # (touching the surface first, should it happen, starts it too).
        start = (np.abs(self.f_vol) > DRIVE_ONSET_N) | self._touched
        if (start > self._drove).any():
            new_drive = start > self._drove
            self.onset_driving_s[new_drive] = self.t_s
            self._drove |= new_drive
            self._motor_on |= new_drive
        drill = cfg.drill
        amp = (drill.vibration_air_n + (self.f_env > 0.0) * self._vib_extra) * mod
        amp = amp * self._motor_on
        self._vib_phase = (self._vib_phase + self.w_vib * self.dt_loop) % (2 * np.pi)
        vib = amp * np.sin(self._vib_phase)
        self._cut += self._k_cut * (z[:, 6] - self._cut)
        self.f_env = self.f_env * (1.0 + self.cut_noise * self._g_cut * self._cut)
        self.f_int = self.f_h - self.f_env - rob.drill_kg * self.a + vib
        self.f_h = self.f_h + cfg.sensors.handle_vibration * vib
        self.bias_int += self._drift_int
        self.bias_h += self._drift_h
        # Idle until driving starts, Driving until the first touch, Contact from then on.
        self.truth[:] = np.maximum(DRIVING * self._drove, CONTACT * self._touched)
        x_q = self._quantise(self.x)
        self.v_meas = (x_q - self._x_meas_prev) / self.dt_loop
        self._x_meas_prev = x_q
        self.x_meas = x_q

    def depth_m(self) -> np.ndarray:
        """The hole's depth below the surface (material removed; no elastic press), m."""
        return self.hole_m.copy()

    def tip_m(self) -> np.ndarray:
        """How far the bit tip is below the surface (elastic press included), m."""
        return np.maximum(self.x - self.surface_m, 0.0)
