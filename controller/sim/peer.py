"""The simulated robot as a UDP peer: the plant in its own process, on its own clock.

`RobotPeer` runs a `SimRobot` (one-row plant) paced by time.monotonic targets (k periods after
the start, never drifting), speaks the phrilab UDP robot protocol (controller.wire.robot_udp,
docs/robot-protocol.md) and, optionally, emulates the two ATI Net F/T boxes, serviced from the
same loop (no threads). Each cycle (`step()`):

1. take the newest valid COMMAND from the controller (HELLO / BYE handled as they come);
2. watchdog: `watchdog_cycles` cycles in a row without a new COMMAND -> FAULT_COMMAND_TIMEOUT;
3. apply v_ref, or, when faulted or without a controller, brake to 0 at `brake_mps2`;
4. advance the plant one cycle, measure;
5. Net F/T boxes (if any) send their record, then the STATE goes to the controller.

`run()` gives the numbers of `step()` in a real robot interface's order: at the cycle's start
the state measured at the end of the last cycle leaves (5), the controller's answer is awaited
until a quarter period before the next start (1), then the plant works (2-4), so its work
never sits between a state and the controller's cycle.

Faults latch until a COMMAND with FLAG_RESET and v_ref = 0 (a new HELLO clears a command
timeout too: the old controller is gone).

    peer = RobotPeer(PeerConfig(port=7600, robot=SimRobotConfig(participant="fast")))
    with peer:
        peer.run(should_stop=lambda: stopping)
"""

from __future__ import annotations

import math
import select
import socket
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from types import TracebackType
from typing import Final

import numpy as np

from controller.drivers.base import RobotState
from controller.drivers.netft_emulator import NetFTEmulator
from controller.drivers.sim import SimRobot, SimRobotConfig
from controller.errors import InputError
from controller.wire import PHASE
from controller.wire.robot_udp import (
    BYE,
    COMMAND,
    COMMAND_BODY,
    COMMAND_SIZE,
    CRC,
    FAULT_BAD_COMMAND,
    FAULT_COMMAND_TIMEOUT,
    FAULT_ESTOP,
    FAULT_NONE,
    FLAG_ESTOP,
    FLAG_RESET,
    HELLO,
    MAGIC,
    STATE,
    STATE_BODY,
    STATUS_BRAKING,
    STATUS_LIMITED,
    STATUS_SIM,
    U32,
    VERSION,
    packet_error,
    period_us,
    seq_ahead,
)

_RECV_BUFFER_BYTES: Final = 256
MAX_DRAIN: Final = 256  # datagrams handled per cycle at most
TIMING_WINDOW_S: Final = 60.0  # cycle periods kept for the timing summary
# run(): the controller's answer is awaited until this fraction of a period before the next
# cycle starts; the rest of the period is for the plant's step.
ANSWER_GUARD: Final = 0.25
# The boxes run on the robot's cycle clock: a period a hair shorter than the robot's makes
# every cycle's service() due (exact equality would lose records to rounding).
_BOX_RATE_MARGIN: Final = 1e-6


@dataclass(frozen=True)
class PeerConfig:
    """The peer's socket, rate, safety behaviour and plant.

    watchdog_cycles: consecutive cycles without a new COMMAND that fault the robot (counted
    from the first COMMAND after a HELLO). brake_mps2: deceleration of the robot's own stop.
    max_speed_mps: |v_ref| above this is clamped (STATUS_LIMITED).
    netft_ports: (interaction, human) ports of the emulated Net F/T boxes on `host`; 0 picks
    a free port. The boxes stream at the robot's rate.
    """

    host: str = "127.0.0.1"
    port: int = 0
    rate_hz: float = 500.0
    robot: SimRobotConfig = field(default_factory=SimRobotConfig)
    netft_ports: tuple[int, int] | None = None
    watchdog_cycles: int = 3
    brake_mps2: float = 2.0
    max_speed_mps: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 4000.0):
            raise InputError(f"sim robot: rate {self.rate_hz!r} Hz not in 1..4000")
        if not 0 <= self.port <= 65535:
            raise InputError(f"sim robot: port {self.port} not in 0..65535")
        if self.watchdog_cycles < 1:
            raise InputError(f"sim robot: watchdog must be >= 1 cycle, got {self.watchdog_cycles}")
        for label, value in (
            ("brake_mps2", self.brake_mps2),
            ("max_speed_mps", self.max_speed_mps),
        ):
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"sim robot: {label} must be > 0, got {value!r}")
        if self.netft_ports is not None:
            if len(self.netft_ports) != 2 or not all(0 <= p <= 65535 for p in self.netft_ports):
                raise InputError(f"sim robot: Net F/T ports {self.netft_ports!r}: two in 0..65535")
            same = self.netft_ports[0] == self.netft_ports[1] and self.netft_ports[0] != 0
            if same or (self.port != 0 and self.port in self.netft_ports):
                raise InputError(
                    f"sim robot: ports {self.port} and Net F/T {self.netft_ports} must differ"
                )


@dataclass(slots=True)
class PeerStats:
    """What the peer did since open(). Received datagrams land in one bucket each:
    commands + superseded + stale + foreign + hellos + byes + the REJECT_REASONS counts."""

    cycles: int = 0
    states_sent: int = 0
    send_errors: int = 0
    received: int = 0
    commands: int = 0  # COMMANDs applied
    superseded: int = 0  # valid COMMANDs replaced within a cycle by a newer one, HELLO or BYE
    stale: int = 0  # COMMANDs with seq not newer than the last accepted (late, replayed)
    foreign: int = 0  # COMMAND / BYE from an address that is not the current controller
    late_commands: int = 0  # applied COMMANDs that answered a state older than the last one
    hellos: int = 0
    byes: int = 0
    rejected: dict[str, int] = field(default_factory=dict)  # REJECT_REASONS -> count
    watchdog_faults: int = 0
    estops: int = 0
    bad_commands: int = 0  # non-finite v_ref
    resets: int = 0  # faults cleared by FLAG_RESET
    rejected_resets: int = 0  # FLAG_RESET with v_ref != 0 or the e-stop asserted
    slips: int = 0  # cycles started more than a period late: the clock was resynchronised

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class PeerTiming:
    """Cycle start times of the last TIMING_WINDOW_S: period and lateness percentiles, us."""

    cycles: int
    period_p50_us: float
    period_p99_us: float
    period_max_us: float
    late_p50_us: float  # start time after its monotonic target
    late_p99_us: float
    late_max_us: float

    def line(self) -> str:
        return (
            f"period p50 {self.period_p50_us:.0f} us, p99 {self.period_p99_us:.0f} us, "
            f"max {self.period_max_us:.0f} us; start late p50 {self.late_p50_us:.0f} us, "
            f"p99 {self.late_p99_us:.0f} us, max {self.late_max_us:.0f} us"
        )


class RobotPeer:
    """The simulated robot behind a UDP socket (and optionally two emulated Net F/T boxes)."""

    def __init__(self, config: PeerConfig | None = None) -> None:
        cfg = config or PeerConfig()
        self.config = cfg
        self.stats = PeerStats()
        self.period_s = 1.0 / cfg.rate_hz
        self._period_us = period_us(cfg.rate_hz)
        self._dv_brake = cfg.brake_mps2 * self.period_s
        self.robot = SimRobot(replace(cfg.robot, rate_hz=cfg.rate_hz))
        self.boxes: tuple[NetFTEmulator, NetFTEmulator] | None = None
        self._sock: socket.socket | None = None
        self._buf = bytearray(_RECV_BUFFER_BYTES)
        self._out = bytearray(STATE_BODY.size + CRC.size)
        self._out_crc_view = memoryview(self._out)[: STATE_BODY.size]
        self._client: tuple[str, int] | None = None
        self._armed = False  # a COMMAND arrived in this session: the watchdog runs
        self._last_cmd_seq = 0
        self._missed = 0  # consecutive cycles without a new COMMAND
        self._v_ref = 0.0  # newest commanded velocity, m/s (clamped)
        self._v_apply = 0.0  # velocity sent to the plant this cycle, m/s
        self._phase = PHASE.NONE
        self._fault = FAULT_NONE
        self._limited = False
        self._seq = 0
        self._t_robot_s = 0.0  # robot cycle clock: seq * period
        self._state: RobotState | None = None  # measured by the last _advance, to send
        self._braking = False
        self._answered = -1  # the state seq the last applied COMMAND answered
        self._forces_int = [0.0] * 6
        self._forces_h = [0.0] * 6
        n = max(2, int(TIMING_WINDOW_S * cfg.rate_hz))
        self._timed = 0  # cycle starts recorded by run()
        self._starts = np.zeros(n)  # cycle start times (monotonic s), ring
        self._late = np.zeros(n)  # start - target, s, ring

    # --- lifecycle -------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("sim robot peer is not open")
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    @property
    def netft_addresses(self) -> tuple[tuple[str, int], tuple[str, int]] | None:
        if self.boxes is None:
            return None
        return (self.boxes[0].address, self.boxes[1].address)

    @property
    def client(self) -> tuple[str, int] | None:
        """The controller's address (sender of the last HELLO), None without one."""
        return self._client

    @property
    def fault(self) -> int:
        """The latched FAULT_* code."""
        return self._fault

    @property
    def v_cmd_mps(self) -> float:
        """The velocity applied to the plant in the last cycle, m/s."""
        return self._v_apply

    def open(self) -> RobotPeer:
        """Bind the robot's socket (and the boxes'), start the plant. InputError if a bind fails."""
        if self._sock is not None:
            return self
        cfg = self.config
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((cfg.host, cfg.port))
        except OSError as exc:
            sock.close()
            raise InputError(f"sim robot: cannot bind {cfg.host}:{cfg.port}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        try:
            if cfg.netft_ports is not None:
                box_rate_hz = cfg.rate_hz * (1.0 + _BOX_RATE_MARGIN)
                clock = self._robot_clock
                boxes = (
                    NetFTEmulator(
                        lambda: self._forces_int,
                        host=cfg.host,
                        port=cfg.netft_ports[0],
                        rate_hz=box_rate_hz,
                        name="interaction",
                        clock=clock,
                    ),
                    NetFTEmulator(
                        lambda: self._forces_h,
                        host=cfg.host,
                        port=cfg.netft_ports[1],
                        rate_hz=box_rate_hz,
                        name="human",
                        clock=clock,
                    ),
                )
                self.boxes = boxes
                boxes[0].open()
                boxes[1].open()
            self.robot.connect()
        except BaseException:
            self.close()
            raise
        self.stats = PeerStats()
        self._timed = 0
        return self

    def close(self) -> None:
        if self.boxes is not None:
            for box in self.boxes:
                box.close()
            self.boxes = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.robot.disconnect()
        self._client = None

    def __enter__(self) -> RobotPeer:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- the loop --------------------------------------------------------------------------

    def run(
        self,
        should_stop: Callable[[], bool],
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> PeerStats:
        """Run cycles at rate_hz until should_stop() is true (checked every cycle).

        Cycle k starts at t0 + k periods (monotonic targets: no drift). A cycle that starts
        more than a period late resynchronises the targets to now (counted in stats.slips):
        the robot's clock slips rather than bursting cycles to catch up.
        """
        sock = self._sock
        if sock is None:
            raise RuntimeError("sim robot peer is not open")
        period = self.period_s
        ring = self._starts.size
        self._advance(self._receive(sock))  # the first state
        t0 = clock()
        k = 0
        while not should_stop():
            target = t0 + k * period
            now = clock()
            if now < target:
                sleep(target - now)
                now = clock()
            late = now - target
            if late > period:
                self.stats.slips += 1
                t0, k, late = now, 0, 0.0
                target = now
            i = self._timed % ring
            self._starts[i] = now
            self._late[i] = late
            self._timed += 1
            self._send(sock)
            got = self._await_answer(sock, target + period * (1.0 - ANSWER_GUARD), clock)
            self._advance(got)
            k += 1
        return self.stats

    def _await_answer(
        self, sock: socket.socket, deadline: float, clock: Callable[[], float]
    ) -> bool:
        """Take datagrams until a COMMAND answers the state just sent, or the deadline;
        True when any new COMMAND was applied (what the watchdog counts)."""
        got = False
        rlist = [sock]
        while True:
            got = self._receive(sock) or got
            if got and self._answered == self._seq:
                return True
            remaining = deadline - clock()
            if remaining <= 0:
                return got
            select.select(rlist, [], [], remaining)

    def step(self) -> None:
        """One robot cycle (see the module docstring), all at once."""
        sock = self._sock
        if sock is None:
            raise RuntimeError("sim robot peer is not open")
        self._advance(self._receive(sock))
        self._send(sock)

    def _advance(self, got: bool) -> None:
        """Watchdog, command (or braking), one plant step and its measurement."""
        stats = self.stats
        if self._armed:
            if got:
                self._missed = 0
            else:
                self._missed += 1
                if self._missed >= self.config.watchdog_cycles and self._fault == FAULT_NONE:
                    self._fault = FAULT_COMMAND_TIMEOUT
                    stats.watchdog_faults += 1
        robot = self.robot
        if self._fault != FAULT_NONE or not self._armed or self._client is None:
            v = self._v_apply
            dv = self._dv_brake
            v = 0.0 if abs(v) <= dv else v - math.copysign(dv, v)
            braking = v != 0.0
        else:
            v = self._v_ref
            braking = False
        self._v_apply = v
        self._braking = braking
        robot.show(self._phase)
        robot.send_command(v)
        self._state = robot.read_state()
        self._seq = (self._seq + 1) & U32
        stats.cycles += 1
        self._t_robot_s = stats.cycles * self.period_s

    def _send(self, sock: socket.socket) -> None:
        """The Net F/T records (if any), then the STATE of the last `_advance`."""
        state = self._state
        if state is None:
            return
        stats = self.stats
        f_int, f_h = state.f_int_n, state.f_h_n
        boxes = self.boxes
        if boxes is not None:
            # The boxes carry the measured forces (sensor noise and bias of the plant); STATE
            # then carries NaN, as a robot without its own sensors would.
            self._forces_int[2] = f_int
            self._forces_h[2] = f_h
            boxes[0].service(self._t_robot_s)
            boxes[1].service(self._t_robot_s)
            f_int = f_h = math.nan
        client = self._client
        if client is None:
            return
        status = STATUS_SIM | (STATUS_BRAKING if self._braking else 0)
        if self._limited:
            status |= STATUS_LIMITED
        STATE_BODY.pack_into(
            self._out,
            0,
            MAGIC,
            VERSION,
            STATE,
            self._seq,
            self._last_cmd_seq,
            self._period_us,
            self._fault,
            status,
            state.truth,
            state.t_s,
            state.x_m,
            state.v_mps,
            f_int,
            f_h,
            state.surface_x_m,
            self._v_apply,
        )
        CRC.pack_into(self._out, STATE_BODY.size, zlib.crc32(self._out_crc_view))
        try:
            sock.sendto(self._out, client)
        except OSError:
            stats.send_errors += 1
            return
        stats.states_sent += 1

    def timing(self) -> PeerTiming:
        """Period and lateness percentiles over the last TIMING_WINDOW_S of cycles."""
        n = min(self._timed, self._starts.size)
        if n < 2:
            return PeerTiming(n, *(math.nan,) * 6)
        i = self._timed % self._starts.size
        starts = np.concatenate([self._starts[i:], self._starts[:i]])[-n:]
        late = np.concatenate([self._late[i:], self._late[:i]])[-n:]
        periods = np.diff(starts) * 1e6
        periods = periods[periods > 0]  # a resynchronised cycle is not a period
        p50, p99 = np.percentile(periods, [50, 99]) if periods.size else (math.nan, math.nan)
        l50, l99 = np.percentile(late * 1e6, [50, 99])
        return PeerTiming(
            cycles=n,
            period_p50_us=float(p50),
            period_p99_us=float(p99),
            period_max_us=float(periods.max()) if periods.size else math.nan,
            late_p50_us=float(l50),
            late_p99_us=float(l99),
            late_max_us=float(late.max() * 1e6),
        )

    # --- internals -------------------------------------------------------------------------

    def _robot_clock(self) -> float:
        return self._t_robot_s

    def _receive(self, sock: socket.socket) -> bool:
        """Handle every queued datagram; True when a new COMMAND was applied this cycle."""
        stats = self.stats
        buf = self._buf
        newest: tuple[int, int, int, int, float] | None = None  # seq, ack, flags, phase, v
        for _ in range(MAX_DRAIN):
            try:
                nbytes, addr = sock.recvfrom_into(buf)
            except BlockingIOError:
                break
            except OSError:
                continue  # ICMP errors from a vanished controller
            stats.received += 1
            reason = packet_error(buf, nbytes)
            kind = buf[3]
            if reason is None and kind not in (COMMAND, HELLO, BYE):
                reason = "wrong_type"
            if reason is not None:
                stats.rejected[reason] = stats.rejected.get(reason, 0) + 1
                continue
            source = (str(addr[0]), int(addr[1]))
            if kind == HELLO:
                stats.hellos += 1
                self._start_session(source)
                if newest is not None:  # queued before the HELLO: the old session's
                    stats.superseded += 1
                    newest = None
                continue
            if source != self._client:
                stats.foreign += 1
                continue
            if kind == BYE:
                stats.byes += 1
                self._client = None
                self._armed = False
                self._phase = PHASE.NONE
                if newest is not None:
                    stats.superseded += 1
                    newest = None
                continue
            assert nbytes == COMMAND_SIZE
            _, _, _, seq, ack, flags, phase, v = COMMAND_BODY.unpack_from(buf)
            if seq_ahead(seq, self._last_cmd_seq) <= 0:
                stats.stale += 1
                continue
            if newest is not None:
                stats.superseded += 1
            self._last_cmd_seq = seq
            newest = (seq, ack, flags, phase, v)
        if newest is None:
            return False
        self._apply(*newest)
        return True

    def _start_session(self, client: tuple[str, int]) -> None:
        if self._client is not None and self._client != client:
            self._phase = PHASE.NONE  # another controller took over
        self._client = client
        self._armed = False
        self._last_cmd_seq = 0
        self._missed = 0
        if self._fault == FAULT_COMMAND_TIMEOUT:
            self._fault = FAULT_NONE

    def _apply(self, seq: int, ack: int, flags: int, phase: int, v: float) -> None:
        stats = self.stats
        stats.commands += 1
        self._answered = ack
        if seq_ahead(self._seq, ack) > 0:
            stats.late_commands += 1
        self._armed = True
        self._phase = phase
        if flags & FLAG_RESET and self._fault != FAULT_NONE:
            if v == 0.0 and not flags & FLAG_ESTOP:
                self._fault = FAULT_NONE
                self._missed = 0
                stats.resets += 1
            else:
                stats.rejected_resets += 1
        if flags & FLAG_ESTOP:
            if self._fault != FAULT_ESTOP:
                stats.estops += 1
            self._fault = FAULT_ESTOP
        if not math.isfinite(v):
            if self._fault == FAULT_NONE:
                stats.bad_commands += 1
                self._fault = FAULT_BAD_COMMAND
            v = 0.0
        vmax = self.config.max_speed_mps
        self._limited = abs(v) > vmax
        self._v_ref = max(-vmax, min(vmax, v))


__all__ = ["PeerConfig", "PeerStats", "PeerTiming", "RobotPeer"]
