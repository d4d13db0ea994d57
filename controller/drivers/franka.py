"""A Franka arm (FR3 or Panda) through libfranka's Python bindings (pylibfranka): `franka://HOST`.

The admittance's v_ref goes out as a Cartesian twist along the station's drilling axis (the other
five components held at zero) through libfranka's Cartesian velocity interface, at the robot's
1 kHz. x and v along the axis come from the robot state: x = axis . (p - p0), with p the
translation of `O_T_EE` and p0 where the tool was when the driver first connected; v = axis .
(J(q) dq)[:3], with J the robot model's zero Jacobian (libfranka's model of the same arm).

One thread owns libfranka's active control (`readOnce` / `writeOnce`) and so the robot's
deadline; the loop exchanges the newest state and command with it:

    robot thread:  readOnce -> publish state -> wait <= answer_window_s for the loop's command
                   for that state (else keep the last one) -> rate limiter -> writeOnce
    loop thread:   read_state (waits for the published state: the robot is the loop's clock)
                   -> compute -> send_command (hands the command over) -> the cycle closes
                   -> between_cycles (wakes the robot thread to write it)

Why a thread and not the loop calling readOnce/writeOnce itself: libfranka's readOnce blocks
until its own UDP timeout (1 s) when the robot goes away, and the robot aborts the motion after
20 missed commands; with the thread the loop notices a silent robot within `state_timeout_s`,
and a late loop cycle (a host stall) costs a held command, not a robot stop. docs/robots.md
gives the measurements.

libfranka requires the commanded twist to be continuous up to jerk (the FCI refuses, with a
reflex, any step in velocity or acceleration beyond its limits). Every command therefore goes
through `RateLimiter` (velocity, acceleration and jerk bounds), in the robot thread, once per
robot cycle; `send_command` returns what the limiter makes of the command.

Faults: a libfranka exception (a reflex, a communication constraints violation, a motion
generator discontinuity, a lost connection) or the loop's commands stopping latches a fault.
The next `read_state` raises DriverError naming it (the loop's robot-fault path: the trial
stops, the console and prompt show the text); later states carry the fault code until the
operator's reset (`request_reset`): then the robot thread runs libfranka's
automatic error recovery, or reconnects, and restarts the motion from rest. Nothing recovers
on its own.

Forces normally come from the two ATI Net F/T sensors (`--sensors netft://A,B`). With
`forces=estimate` the robot's own external-force estimate `O_F_ext_hat_K` (along the axis) is
reported as F_int, and as F_h too (the robot cannot tell the two apart): explicitly a
lower-quality fallback, from joint torque sensing and the robot's dynamic model.

    with FrankaRobot(parse_franka_url("franka://172.16.0.2?axis=z&frame=tool")) as robot:
        state = robot.read_state(robot.state_timeout_s)
        sent = robot.send_command(v_ref_mps)
"""

from __future__ import annotations

import ipaddress
import math
import os
import re
import select
import socket
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any, Final, Literal
from urllib.parse import parse_qsl

import numpy as np

from controller.drivers.base import DriverError, DriverTimeout, RobotDriver, RobotState
from controller.errors import InputError

URL_SCHEME: Final = "franka://"
RATE_HZ: Final = 1000.0  # the FCI's control rate; libfranka has no other
PERIOD_S: Final = 1.0 / RATE_HZ

# RobotState.fault codes of this driver (1 is the loop's "commands stopped" as in the UDP
# protocol: the controller clears it between trials by itself).
FAULT_NONE: Final = 0
FAULT_COMMAND_TIMEOUT: Final = 1  # the loop sent no command for watchdog_cycles robot cycles
FAULT_REFLEX: Final = 10  # libfranka ControlException: the robot aborted the motion
FAULT_COMMAND: Final = 11  # libfranka refused a command (start control, recovery)
FAULT_CONNECTION: Final = 12  # libfranka NetworkException: the link to the robot is gone
FAULT_NAMES: Final = {
    FAULT_NONE: "none",
    FAULT_COMMAND_TIMEOUT: "command timeout",
    FAULT_REFLEX: "reflex",
    FAULT_COMMAND: "command refused",
    FAULT_CONNECTION: "connection lost",
}

Frame = Literal["tool", "base"]
Forces = Literal["sensors", "estimate"]
_AXES: Final = {"x": 0, "y": 1, "z": 2}
_HOSTNAME_LABEL = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
_ERROR_NAMES = re.compile(r'"([a-z_0-9]+)"')
_STOP_WAIT_S: Final = 1.0  # disconnect(): time allowed to brake to rest before finishing
LOST_AFTER_S: Final = 1.0  # no state for this long: the link is lost (libfranka's UDP timeout)
SETTLE_S: Final = 0.1  # after a recovery or a reconnection: the loop runs on its own first


@dataclass(frozen=True)
class FrankaConfig:
    """One Franka arm behind its FCI address.

    axis: the drilling axis as a unit vector, in `frame`: "tool" (the end-effector frame; its
    direction in the base frame is taken when the driver first connects and then held, so the
    drilling line does not turn with small orientation errors) or "base" (the robot's base).
    Limits (m/s, m/s^2, m/s^3) bound the commanded twist; the defaults sit below the FR3's
    Cartesian limits (3 m/s, 9 m/s^2, 4500 m/s^3) and above the loop's own safety limits.
    """

    host: str
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    frame: Frame = "tool"
    forces: Forces = "sensors"  # "estimate": F_int = F_h = axis . O_F_ext_hat_K (fallback)
    max_speed_mps: float = 0.5
    max_accel_mps2: float = 5.0
    max_jerk_mps3: float = 2000.0
    answer_window_s: float = 0.0005  # how long a robot cycle waits for the loop's command
    watchdog_cycles: int = 20  # robot cycles without a loop command -> brake and fault
    state_timeout_s: float = 0.02  # read_state's suggested timeout (the FCI's own 20 cycles)
    connect_timeout_s: float = 5.0
    realtime: Literal["ignore", "enforce"] = "ignore"  # libfranka's real-time kernel check
    # The robot's collision reflex thresholds: torques per joint (N m), Cartesian wrench (N, N m).
    collision_torques_nm: tuple[float, ...] = (70.0, 70.0, 70.0, 70.0, 10.0, 10.0, 10.0)
    collision_wrench: tuple[float, ...] = (150.0, 150.0, 150.0, 40.0, 40.0, 40.0)

    def __post_init__(self) -> None:
        check_host(self.host, "franka host")
        axis = np.asarray(self.axis, dtype=float)
        norm = float(np.linalg.norm(axis)) if axis.shape == (3,) else 0.0
        if not (math.isfinite(norm) and abs(norm - 1.0) < 1e-9):
            raise InputError(f"franka axis must be a unit 3-vector, got {self.axis!r}")
        if self.frame not in ("tool", "base"):
            raise InputError(f"franka frame must be 'tool' or 'base', got {self.frame!r}")
        if self.forces not in ("sensors", "estimate"):
            raise InputError(f"franka forces must be 'sensors' or 'estimate', got {self.forces!r}")
        if self.realtime not in ("ignore", "enforce"):
            raise InputError(
                f"franka realtime must be 'ignore' or 'enforce', got {self.realtime!r}"
            )
        for name in (
            "max_speed_mps",
            "max_accel_mps2",
            "max_jerk_mps3",
            "state_timeout_s",
            "connect_timeout_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"franka {name} must be > 0, got {value!r}")
        if not (math.isfinite(self.answer_window_s) and 0 <= self.answer_window_s <= 0.0008):
            raise InputError(
                f"franka answer_window_s must be 0-0.8 ms (a robot cycle is 1 ms), "
                f"got {self.answer_window_s!r}"
            )
        if not 1 <= self.watchdog_cycles <= 1000:
            raise InputError(f"franka watchdog_cycles must be 1-1000, got {self.watchdog_cycles}")
        if len(self.collision_torques_nm) != 7 or len(self.collision_wrench) != 6:
            raise InputError("franka collision thresholds: 7 joint torques and a 6-wrench")


def check_host(host: str, what: str) -> str:
    """An IPv4 address or a host name; InputError naming `what` otherwise."""
    if not isinstance(host, str) or not host:
        raise InputError(f"{what} must be a non-empty string")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise InputError(f"{what} {host!r} is not a valid IPv4 address") from None
    elif len(host) > 253 or not all(_HOSTNAME_LABEL.match(p) for p in host.split(".")):
        raise InputError(f"{what} {host!r} is not a valid host name")
    return host


def parse_franka_url(text: str, **options: Any) -> FrankaConfig:
    """`franka://HOST[?axis=[-]x|y|z&frame=tool|base&forces=sensors|estimate&timeout_ms=N]`.

    HOST is the robot's FCI address (IPv4 or host name; libfranka always uses TCP port 1337).
    Keyword options override the defaults of `FrankaConfig` for the rest. InputError names the
    problem.
    """
    if not isinstance(text, str) or not text.lower().startswith(URL_SCHEME):
        raise InputError(f"--robot {text!r}: expected franka://HOST[?axis=z&frame=tool]")
    rest = text[len(URL_SCHEME) :]
    host, _, query = rest.partition("?")
    if not host or any(c.isspace() or c in "/#@[]:," for c in host):
        raise InputError(
            f"--robot {text!r}: expected franka://HOST (an IPv4 address or host name; no port: "
            f"libfranka always uses 1337)"
        )
    check_host(host, f"--robot {text!r}: host")
    fields: dict[str, Any] = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        if key in fields or (key == "timeout_ms" and "state_timeout_s" in fields):
            raise InputError(f"--robot {text!r}: {key} given twice")
        if key == "axis":
            sign, name = (-1.0, value[1:]) if value.startswith("-") else (1.0, value.lstrip("+"))
            if name not in _AXES:
                raise InputError(f"--robot {text!r}: axis {value!r} is not one of [-]x, y, z")
            axis = [0.0, 0.0, 0.0]
            axis[_AXES[name]] = sign
            fields["axis"] = tuple(axis)
        elif key in ("frame", "forces"):
            fields[key] = value
        elif key == "timeout_ms":
            try:
                fields["state_timeout_s"] = float(value) / 1e3
            except ValueError:
                raise InputError(
                    f"--robot {text!r}: timeout_ms {value!r} is not a number"
                ) from None
        else:
            raise InputError(
                f"--robot {text!r}: unknown option {key!r} (axis, frame, forces, timeout_ms)"
            )
    try:
        return FrankaConfig(host=host, **{**fields, **options})
    except InputError as exc:
        raise InputError(f"--robot {text!r}: {exc}") from None


class RateLimiter:
    """A scalar velocity command made continuous up to jerk, one step per robot cycle (dt s).

    Per step, with e = v_target - v: the largest acceleration toward the target from which a
    ramp down at the jerk bound still ends at the target (the discrete braking distance),
    a* = sign(e) min(a_max, j (sqrt(dt^2 / 4 + 2 |e| / j) - dt / 2), |e| / dt), reached from
    the last acceleration by at most j_max dt; then v += a dt. Backward differences over 1 ms,
    as the FCI checks them, thus stay within a_max and j_max exactly; v overshoots a target
    (and the clamp v_max) by at most j_max dt^2 (2 mm/s at the defaults).
    """

    def __init__(self, v_max: float, a_max: float, j_max: float, dt: float = PERIOD_S) -> None:
        self.v_max, self.a_max, self.j_max, self.dt = v_max, a_max, j_max, dt
        self.state = (0.0, 0.0)  # (v m/s, a m/s^2), replaced whole (read from another thread)

    def reset(self) -> None:
        """At rest: a new motion starts from zero velocity and acceleration."""
        self.state = (0.0, 0.0)

    def preview(self, target: float) -> float:
        """The velocity the next step() toward target gives, without taking the step."""
        return self._next(target)[0]

    def step(self, target: float) -> float:
        self.state = nxt = self._next(target)
        return nxt[0]

    @property
    def at_rest(self) -> bool:
        v, a = self.state
        return v == 0.0 and a == 0.0

    def _next(self, target: float) -> tuple[float, float]:
        v, a = self.state
        if not math.isfinite(target):
            target = 0.0
        target = min(max(target, -self.v_max), self.v_max)
        e = target - v
        dt, jdt = self.dt, self.j_max * self.dt
        if e == 0.0 and abs(a) <= jdt:
            return (v, 0.0) if a != 0.0 else (v, a)
        j = self.j_max
        braking = j * (math.sqrt(0.25 * dt * dt + 2.0 * abs(e) / j) - 0.5 * dt)
        mag = min(self.a_max, braking, abs(e) / dt)
        want = math.copysign(mag, e)
        a_new = min(max(want, a - jdt), a + jdt)
        a_new = min(max(a_new, -self.a_max), self.a_max)
        return v + a_new * dt, a_new


@dataclass(slots=True)
class FrankaStats:
    """Counts since connect(); `robot_success_rate` is libfranka's control_command_success_rate
    (fraction of the last 100 commands that reached the robot in time)."""

    states: int = 0  # robot states the robot thread published
    skipped: int = 0  # published but superseded before the loop read them (the loop was late)
    answered: int = 0  # robot cycles that went out with the loop's command for that state
    held: int = 0  # robot cycles that went out with the previous command (the loop was late)
    watchdog_trips: int = 0
    faults: int = 0
    recoveries: int = 0  # automatic error recoveries run on reset
    reconnects: int = 0
    robot_success_rate: float = 1.0
    waits_without_gil: bool = False  # libfranka's state socket found (see _state_ready)
    last_fault: str = ""

    def as_dict(self) -> dict[str, int | float | bool | str]:
        return asdict(self)


@dataclass(slots=True)
class _Shared:
    """What the robot thread and the loop exchange, under `FrankaRobot._cond`."""

    state: tuple[int, float, float, float, float, float, int] | None = None
    published: int = 0  # states published so far
    taken: int = 0  # the count `published` had when the loop last read
    command: float = 0.0  # the loop's newest v_ref target, m/s
    command_for: int = 0  # `published` count the newest command answers
    commands: int = 0  # commands received from the loop
    fault: int = FAULT_NONE
    fault_text: str = ""
    fault_raised: bool = True  # whether read_state has raised the current fault yet
    reset: bool = False  # the operator asked for a reset
    stop: bool = False  # disconnect() asked the robot thread to finish
    alive: bool = False  # a connection to the robot exists


@contextmanager
def _scheduling_kept() -> Iterator[None]:
    """The calling thread's scheduling policy and priority as they were before the block.

    libfranka raises the thread that opens a robot to SCHED_FIFO 99 (even with kIgnore,
    when it may): the caller's thread (the controller's main loop, a test's main thread)
    must not stay there, or everything it forks later inherits it and can starve the
    machine. The robot thread gets its priority from libfranka's control loop itself."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            try:
                os.sched_setscheduler(0, policy, param)
            except OSError:  # lowering one's own priority is always allowed; be safe anyway
                pass


class FrankaRobot(RobotDriver):
    """RobotDriver over a Franka arm (see the module docstring)."""

    def __init__(self, config: FrankaConfig) -> None:
        self.config = config
        self.rate_hz = RATE_HZ
        self.stats = FrankaStats()
        self.limiter = RateLimiter(
            config.max_speed_mps, config.max_accel_mps2, config.max_jerk_mps3
        )
        self._cond = threading.Condition()
        self._s = _Shared()
        self._thread: threading.Thread | None = None
        self._robot: Any = None  # pylibfranka.Robot
        self._model: Any = None
        self._axis_base = np.zeros(3)  # drilling axis in the base frame
        self._p0: np.ndarray | None = None  # origin of x, base frame, m
        self._w = np.zeros(7)  # axis . J[:3]: joint velocities -> v along the axis
        self._estop = False
        self._pf: Any = None  # the pylibfranka module
        self._fd: int | None = None  # libfranka's UDP state socket, waited on without the GIL
        self.last_sent_mps = 0.0  # what the robot thread last wrote along the axis
        self.robot_v_cmd_mps = math.nan  # the robot's echo of the command it received (O_dP_EE_c)

    # --- lifecycle -------------------------------------------------------------------------

    @property
    def paces_loop(self) -> bool:
        return True

    @property
    def state_timeout_s(self) -> float:
        return self.config.state_timeout_s

    @property
    def reconnects_on_reset(self) -> bool:
        return True  # a lost libfranka connection is re-opened only on the operator's reset

    def link_stats(self) -> Mapping[str, int | float | bool | str]:
        """The robot thread's counts since connect() (FrankaStats)."""
        return self.stats.as_dict()

    @property
    def connected(self) -> bool:
        return self._thread is not None

    @property
    def axis_base(self) -> np.ndarray:
        """The drilling axis in the robot's base frame (unit vector)."""
        return self._axis_base.copy()

    def connect(self) -> None:
        """Connect, start the Cartesian velocity motion from rest, wait for its first state.

        DriverError when the robot cannot be reached; a robot that reports errors (or refuses
        the motion) is connected faulted, to be cleared by the operator's reset.
        """
        if self._thread is not None:
            return
        try:
            import pylibfranka
        except ImportError as exc:
            raise DriverError(f"{self._label()}: pylibfranka is not installed ({exc})") from exc
        self._pf = pylibfranka
        self._s = _Shared()
        self.stats = FrankaStats()
        state = self._open()  # raises DriverError: nothing to recover from at start
        self._s.alive = True
        if state.current_errors:
            self._fault(FAULT_REFLEX, f"the robot reports errors: {state.current_errors}")
        self._thread = threading.Thread(target=self._run, name="franka", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.config.connect_timeout_s
        with self._cond:
            while self._s.published == 0 and not self._s.fault:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            ok = self._s.published > 0 or self._s.fault
        if not ok:
            self.disconnect()
            raise DriverTimeout(
                f"{self._label()}: no state within {self.config.connect_timeout_s:g} s of "
                f"starting the motion"
            )

    def disconnect(self) -> None:
        """Brake to rest, finish the motion and close. Safe twice."""
        thread = self._thread
        if thread is None:
            return
        with self._cond:
            self._s.stop = True
            self._cond.notify_all()
        thread.join(timeout=_STOP_WAIT_S + 2.0)  # a blocked readOnce returns within 1 s
        self._thread = None
        self._robot = self._model = None

    # --- the loop's calls ------------------------------------------------------------------

    def read_state(self, timeout_s: float) -> RobotState:
        """The newest state the robot thread published; waits up to timeout_s for a new one.

        Raises DriverError once for each new fault (its name and libfranka's words), at once
        while the robot is unreachable, and DriverTimeout when no state came in time.
        """
        s, cond = self._s, self._cond
        with cond:
            deadline = time.monotonic() + timeout_s
            while s.published == s.taken and s.alive and s.fault_raised:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DriverTimeout(
                        f"robot {self._label()}: no state for {timeout_s * 1e3:.1f} ms "
                        f"(the robot stopped streaming, or the link is down)"
                    )
                cond.wait(left)
            if not s.fault_raised:
                s.fault_raised = True
                raise DriverError(s.fault_text)
            if s.published == s.taken:  # not alive: nothing will come until a reset
                raise DriverError(s.fault_text or f"robot {self._label()}: not connected")
            if s.published - s.taken > 1:
                self.stats.skipped += s.published - s.taken - 1
            s.taken = s.published
            st = s.state
        assert st is not None
        seq, t_s, x, v, f_int, f_h, fault = st
        return RobotState(seq=seq, t_s=t_s, x_m=x, v_mps=v, f_int_n=f_int, f_h_n=f_h, fault=fault)

    def send_command(self, v_ref_mps: float) -> float:
        """Hand v_ref (m/s along the axis) to the robot thread for the state last read (it goes
        out at `between_cycles`, or at the end of the answer window); returns the velocity the
        rate limiter makes of it (what goes out if it is in time)."""
        v = float(v_ref_mps)
        if self._estop or not math.isfinite(v):
            v = 0.0
        s = self._s
        with self._cond:  # no wake-up here: the robot thread is woken in between_cycles
            s.command = v
            s.command_for = s.taken
            s.commands += 1
        if s.fault:
            return 0.0
        return self.limiter.preview(v)

    def between_cycles(self) -> None:
        """The loop's cycle is closed: wake the robot thread to write the command now. Woken
        from send_command, it would take the interpreter inside the loop's compute window
        (the forced switch after 0.2 ms, then its ~100 us of writeOnce and Jacobian); not woken
        at all, it writes at the end of its answer window."""
        with self._cond:
            self._cond.notify_all()

    def set_estop(self, on: bool) -> None:
        """While asserted the robot thread brakes the twist to rest (as fast as the limits
        allow: the FCI refuses a step to zero)."""
        self._estop = bool(on)

    def request_reset(self) -> None:
        """The operator's reset: clear a watchdog fault, run libfranka's automatic error recovery
        after a reflex, or reconnect after a lost link (in the robot thread, off the loop)."""
        with self._cond:
            self._s.reset = True
            self._cond.notify_all()

    def link_quality(self) -> float:
        """libfranka's control_command_success_rate of the newest state, 0..1."""
        return self.stats.robot_success_rate

    @property
    def fault_text(self) -> str:
        return self._s.fault_text

    # --- the robot thread ------------------------------------------------------------------

    def _label(self) -> str:
        return f"franka://{self.config.host}"

    def _open(self) -> Any:
        """Connect to the robot, set its collision behaviour; its first state."""
        with _scheduling_kept():
            return self._open_robot()

    def _open_robot(self) -> Any:
        pf, cfg = self._pf, self.config
        rt = pf.RealtimeConfig.kEnforce if cfg.realtime == "enforce" else pf.RealtimeConfig.kIgnore
        before = _udp_sockets()
        try:
            robot = pf.Robot(cfg.host, rt)
            new = _udp_sockets() - before
            model = robot.load_model()
            torques = list(cfg.collision_torques_nm)
            wrench = list(cfg.collision_wrench)
            robot.set_collision_behavior(torques, torques, wrench, wrench)
            state = robot.read_once()
        except Exception as exc:  # pylibfranka raises RuntimeError subclasses
            raise DriverError(f"robot {self._label()}: cannot connect: {exc}") from exc
        self._robot, self._model = robot, model
        self._fd = new.pop() if len(new) == 1 else None
        self.stats.waits_without_gil = self._fd is not None
        pose = np.asarray(state.O_T_EE, dtype=float).reshape(4, 4, order="F")
        if self._p0 is None:  # the origin and the axis outlive reconnects: x must not jump
            axis = np.asarray(cfg.axis, dtype=float)
            self._axis_base = pose[:3, :3] @ axis if cfg.frame == "tool" else axis
            self._p0 = pose[:3, 3].copy()
        self._update_projection(state)
        return state

    def _update_projection(self, state: Any) -> None:
        jac = np.asarray(self._model.zero_jacobian(state), dtype=float).reshape(7, 6)
        self._w = jac[:, :3] @ self._axis_base

    def _publish(self, state: Any, fault: int) -> None:
        p = state.O_T_EE
        a, p0 = self._axis_base, self._p0
        assert p0 is not None
        x = a[0] * (p[12] - p0[0]) + a[1] * (p[13] - p0[1]) + a[2] * (p[14] - p0[2])
        v = float(np.dot(self._w, state.dq))
        if self.config.forces == "estimate":
            f = state.O_F_ext_hat_K
            f_int = f_h = a[0] * f[0] + a[1] * f[1] + a[2] * f[2]
        else:
            f_int = f_h = math.nan
        t_s = state.time.to_sec()
        tw = state.O_dP_EE_c
        self.robot_v_cmd_mps = a[0] * tw[0] + a[1] * tw[1] + a[2] * tw[2]
        rate = float(state.control_command_success_rate)
        if math.isfinite(rate):  # undefined (NaN) before the robot has counted commands
            self.stats.robot_success_rate = rate
        with self._cond:
            s = self._s
            s.state = (int(round(t_s * 1e3)), t_s, float(x), v, f_int, f_h, fault)
            s.published += 1
            self.stats.states += 1
            self._cond.notify_all()

    def _fault(self, code: int, text: str) -> None:
        """Latch a fault: read_state raises it once, states then carry `code` until reset."""
        names = ", ".join(_ERROR_NAMES.findall(text))
        full = f"robot fault: {names or FAULT_NAMES.get(code, str(code))} ({self._label()}: {text})"
        with self._cond:
            s = self._s
            if code == FAULT_CONNECTION:
                s.alive = False
            if s.fault and code != FAULT_CONNECTION:
                return
            raised = s.fault_raised if s.fault else False  # a lost link after a fault: told
            s.fault, s.fault_text, s.fault_raised = code, full, raised
            self.stats.faults += 1
            self.stats.last_fault = full
            self._cond.notify_all()

    def _clear_fault(self) -> None:
        with self._cond:
            s = self._s
            s.fault, s.fault_text, s.fault_raised = FAULT_NONE, "", True

    def _take_reset(self) -> bool:
        with self._cond:
            pending, self._s.reset = self._s.reset, False
            return pending

    def _run(self) -> None:
        """The robot thread: active control while healthy; states without control while
        faulted (the loop stays on the robot's clock); recovery and reconnection on reset."""
        s = self._s
        try:
            while not s.stop:
                if not s.alive:
                    self._reconnect_on_reset()
                elif s.fault:
                    self._monitor()
                else:
                    self._motion()
        except BaseException as exc:  # a bug here must not leave the loop waiting forever
            self._fault(FAULT_CONNECTION, f"robot thread failed: {exc!r}")

    def _motion(self) -> None:
        pf = self._pf
        try:
            ctl = self._robot.start_cartesian_velocity_control(pf.ControllerMode.CartesianImpedance)
        except pf.NetworkException as exc:
            self._fault(FAULT_CONNECTION, str(exc))
            return
        except Exception as exc:
            self._fault(FAULT_COMMAND, f"cannot start the motion: {exc}")
            return
        self.limiter.reset()
        with self._cond:  # a command sent while faulted is stale: the motion starts at rest
            self._s.command = 0.0
        try:
            self._control(ctl)
        finally:
            del ctl  # releases libfranka's control: the next motion needs it

    def _control(self, ctl: Any) -> None:
        """One motion: every robot cycle, read, publish, take the loop's command, limit, write."""
        pf, s, cfg = self._pf, self._s, self.config
        cond, limiter, a = self._cond, self.limiter, self._axis_base
        window = cfg.answer_window_s
        silent = 0  # robot cycles without a new command from the loop
        seen = s.commands
        stop_by = math.inf
        while True:
            if not self._state_ready():
                self._fault(FAULT_CONNECTION, f"no state for {LOST_AFTER_S:g} s")
                return
            try:
                state, _ = ctl.readOnce()
            except pf.NetworkException as exc:
                self._fault(FAULT_CONNECTION, str(exc))
                return
            except Exception as exc:
                self._fault(FAULT_REFLEX, str(exc))
                return
            self._publish(state, s.fault)
            with cond:
                mine = s.published
                if window > 0:
                    deadline = time.monotonic() + window
                    while s.command_for != mine and not s.stop:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        cond.wait(left)
                fresh, seen = s.commands != seen, s.commands
                target, answered, stop = s.command, s.command_for == mine, s.stop
                reset, s.reset = s.reset, False
            if answered:
                self.stats.answered += 1
            else:
                self.stats.held += 1
            if reset and s.fault == FAULT_COMMAND_TIMEOUT:
                self._clear_fault()
            # Armed by the loop's first command (it may take its time to start), as the UDP peer.
            silent = 0 if fresh or seen == 0 else silent + 1
            if silent >= cfg.watchdog_cycles and not s.fault:
                self.stats.watchdog_trips += 1
                self._fault(
                    FAULT_COMMAND_TIMEOUT,
                    f"no command from the loop for {silent} robot cycles: braking to rest",
                )
            if s.fault or self._estop or stop:
                target = 0.0
            if stop and stop_by == math.inf:
                stop_by = time.monotonic() + _STOP_WAIT_S
            v = limiter.step(target)
            cmd = pf.CartesianVelocities([a[0] * v, a[1] * v, a[2] * v, 0.0, 0.0, 0.0])
            if stop and (limiter.at_rest or time.monotonic() > stop_by):
                cmd.motion_finished = True
            try:
                ctl.writeOnce(cmd)
            except pf.NetworkException as exc:
                self._fault(FAULT_CONNECTION, str(exc))
                return
            except Exception as exc:
                self._fault(FAULT_REFLEX, str(exc))
                return
            self.last_sent_mps = v
            if cmd.motion_finished:
                return
            self._update_projection(state)  # for the next state: J moves little in 1 ms

    def _state_ready(self) -> bool:
        """Wait for the robot's next state datagram with the interpreter released; False when
        none came within LOST_AFTER_S. pylibfranka holds the GIL while its readOnce blocks
        (up to a period, and 1 s when the robot is gone), which would stop every other thread
        of the controller, the loop's included; called with a state queued it returns at once."""
        if self._fd is None:
            return True  # socket not found: readOnce blocks (and holds the GIL) itself
        try:
            ready, _, _ = select.select([self._fd], [], [], LOST_AFTER_S)
        except (OSError, ValueError):
            return True  # let readOnce report what happened to the socket
        return bool(ready)

    def _monitor(self) -> None:
        """Faulted: publish states without control until the operator's reset, then recover.
        At most one a robot period: without a motion libfranka's read_once returns as fast
        as it is called (franka-sim's idle stream is not paced), and the loop follows it."""
        pf, s = self._pf, self._s
        next_t = time.monotonic()
        while not s.stop:
            if self._take_reset():
                self._recover()
                return
            now = time.monotonic()
            if next_t > now:
                time.sleep(next_t - now)
            next_t = max(next_t + PERIOD_S, time.monotonic() - PERIOD_S)
            if not self._state_ready():
                self._fault(FAULT_CONNECTION, f"no state for {LOST_AFTER_S:g} s")
                return
            try:
                state = self._robot.read_once()
            except pf.NetworkException as exc:
                self._fault(FAULT_CONNECTION, str(exc))
                return
            except Exception:
                continue  # the robot is busy with another operation: next period
            self._update_projection(state)
            self._publish(state, s.fault)

    def _recover(self) -> None:
        """libfranka's automatic error recovery after a reflex; the motion then restarts."""
        s = self._s
        if s.fault != FAULT_COMMAND_TIMEOUT:
            try:
                self._robot.automatic_error_recovery()
            except Exception as exc:
                with self._cond:  # still faulted: the operator may reset again
                    s.fault_text = f"robot fault: recovery failed ({self._label()}: {exc})"
                return
            self.stats.recoveries += 1
            self._settle()
        self._clear_fault()

    def _settle(self) -> None:
        """After a blocking libfranka call (recovery, connection: it holds the interpreter for
        tens of milliseconds), let the loop cycle on its own clock for SETTLE_S before states
        flow again: it reads the force sensors meanwhile, whose freshness check would else
        fail on the first state."""
        with self._cond:
            self._s.alive = False
            self._cond.notify_all()
        time.sleep(SETTLE_S)
        with self._cond:
            self._s.alive = True

    def _reconnect_on_reset(self) -> None:
        """No connection: wait for the operator's reset, then connect again."""
        s = self._s
        with self._cond:
            while not s.reset and not s.stop:
                self._cond.wait(0.1)
            s.reset = False
        if s.stop:
            return
        self._robot = self._model = None
        try:
            state = self._open()
        except DriverError as exc:
            with self._cond:
                s.fault_text = f"robot fault: reconnect failed ({exc})"
            return
        self.stats.reconnects += 1
        self._settle()
        self._clear_fault()
        if state.current_errors:
            self._fault(FAULT_REFLEX, f"the robot reports errors: {state.current_errors}")


def _udp_sockets() -> set[int]:
    """This process's UDP socket descriptors (Linux /proc): libfranka's state socket is the
    one that a Robot() adds."""
    found: set[int] = set()
    try:
        names = os.listdir("/proc/self/fd")
    except OSError:
        return found
    for name in names:
        fd = int(name)
        try:
            if not os.readlink(f"/proc/self/fd/{fd}").startswith("socket:"):
                continue
            probe = socket.socket(fileno=os.dup(fd))
        except OSError:
            continue
        try:
            if probe.type == socket.SOCK_DGRAM:
                found.add(fd)
        finally:
            probe.close()
    return found


__all__ = [
    "FAULT_COMMAND",
    "FAULT_COMMAND_TIMEOUT",
    "FAULT_CONNECTION",
    "FAULT_NAMES",
    "FAULT_NONE",
    "FAULT_REFLEX",
    "RATE_HZ",
    "FrankaConfig",
    "FrankaRobot",
    "FrankaStats",
    "RateLimiter",
    "check_host",
    "parse_franka_url",
]
