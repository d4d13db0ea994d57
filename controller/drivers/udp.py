"""The `UdpRobot` driver: a robot speaking the phrilab UDP protocol (controller.wire.robot_udp,
docs/robot-protocol.md). The robot's STATE packets are the loop's clock (`paces_loop`).

    with UdpRobot(parse_udp_url("udp://127.0.0.1:7600")) as robot:
        while True:
            state = robot.read_state(robot.state_timeout_s)
            robot.send_command(v_ref_mps)
"""

from __future__ import annotations

import math
import select
import socket
import time
import zlib
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Final

import numpy as np

from controller.drivers.base import (
    STATE_TIMEOUT_PERIODS,
    DriverError,
    DriverTimeout,
    RobotDriver,
    RobotState,
    open_udp,
)
from controller.endpoints import parse_host_port
from controller.errors import InputError
from controller.wire import PHASE
from controller.wire.robot_udp import (
    BYE,
    COMMAND,
    COMMAND_BODY,
    COMMAND_SIZE,
    CRC,
    DEFAULT_PORT,
    FLAG_ESTOP,
    FLAG_RESET,
    HELLO,
    MAGIC,
    STATE,
    STATE_BODY,
    STATE_SIZE,
    STATUS_SIM,
    U32,
    VERSION,
    SessionPacket,
    packet_error,
    period_us,
    seq_ahead,
)

TIMEOUT_PERIODS: Final = STATE_TIMEOUT_PERIODS  # read_state's suggested timeout
MAX_DRAIN: Final = 4096  # datagrams handled per read_state at most, so a flood cannot stall it
_RECV_BUFFER_BYTES: Final = 256  # > STATE_SIZE, so an oversized datagram shows as oversized
_HELLO_RESEND_S: Final = 0.1  # UDP may lose the HELLO: resend this often while connecting


# --- addresses -----------------------------------------------------------------------------

URL_SCHEME: Final = "udp://"


def parse_udp_url(text: str, **options: float | str | int) -> UdpRobotConfig:
    """`udp://HOST:PORT` -> UdpRobotConfig (other fields from `options` or their defaults)."""
    if not isinstance(text, str) or not text.lower().startswith(URL_SCHEME):
        raise InputError(f"--robot {text!r}: expected udp://HOST:PORT")
    rest = text[len(URL_SCHEME) :]
    host, port = parse_host_port(rest, f"--robot {rest!r}")
    return UdpRobotConfig(host=host, port=port, **options)  # type: ignore[arg-type]


# --- the driver ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class UdpRobotConfig:
    """A robot speaking the phrilab UDP protocol at `host:port`.

    rate_hz: the loop rate; the robot's STATE period must match it within 1 %.
    timeout_periods: read_state's suggested timeout (`state_timeout_s`), in robot periods.
    max_speed_mps: the driver's own |v_ref| limit (a backstop behind the safety layer's).
    """

    host: str
    port: int = DEFAULT_PORT
    rate_hz: float = 500.0
    connect_timeout_s: float = 1.0
    timeout_periods: float = TIMEOUT_PERIODS
    max_speed_mps: float = 0.5
    local_host: str = "0.0.0.0"
    local_port: int = 0  # 0: any free port

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise InputError("UDP robot: host must be a non-empty string")
        if not 1 <= self.port <= 65535:
            raise InputError(f"UDP robot: port {self.port} is not in 1..65535")
        if not 0 <= self.local_port <= 65535:
            raise InputError(f"UDP robot: local_port {self.local_port} is not in 0..65535")
        for label, value in (
            ("rate_hz", self.rate_hz),
            ("connect_timeout_s", self.connect_timeout_s),
            ("timeout_periods", self.timeout_periods),
            ("max_speed_mps", self.max_speed_mps),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(f"UDP robot: {label} must be > 0, got {value!r}")

    @property
    def address(self) -> str:
        return f"udp://{self.host}:{self.port}"


@dataclass(slots=True)
class UdpRobotStats:
    """Datagram counts since connect(). Every received datagram lands in exactly one of
    valid, stale, foreign or a REJECT_REASONS bucket; `skipped` and `lost` count states."""

    received: int = 0  # datagrams read from the socket
    valid: int = 0  # STATE packets accepted (newer than every earlier one)
    skipped: int = 0  # valid, but a newer one was queued behind it: the loop fell behind
    lost: int = 0  # robot sequence numbers never seen (gaps)
    stale: int = 0  # late or replayed: sequence not newer than the newest accepted
    foreign: int = 0  # valid packets from an address other than the robot's
    truncated: int = 0
    oversized: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    wrong_type: int = 0
    bad_checksum: int = 0
    socket_errors: int = 0  # recv errors (e.g. ICMP port unreachable)
    timeouts: int = 0  # read_state calls that raised DriverTimeout
    commands_sent: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def dropped(self) -> int:
        """Datagrams dropped for any reason."""
        return self.received - self.valid


class UdpRobot(RobotDriver):
    """A robot over the phrilab UDP protocol; its STATE packets pace the loop.

    connect() sends HELLO (again every 0.1 s) until the first valid STATE, and checks the
    robot's period against rate_hz. read_state(timeout_s) returns the newest valid STATE,
    blocking until one arrives; send_command(v_ref) answers it. Faults the robot reports come
    back in RobotState.fault (RobotFault codes); `request_reset()` clears them, `set_estop()`
    asserts the e-stop flag, `show(phase)` sets the trial phase sent with each command.
    """

    def __init__(self, config: UdpRobotConfig) -> None:
        self.config = config
        self.rate_hz = float(config.rate_hz)
        self.stats = UdpRobotStats()
        self._period_s = 1.0 / self.rate_hz
        self._sock: socket.socket | None = None
        self._rlist: list[socket.socket] = []
        self._robot: tuple[str, int] = ("", 0)
        self._buf = bytearray(_RECV_BUFFER_BYTES)
        self._view = memoryview(self._buf)
        self._state_crc_view = self._view[: STATE_BODY.size]
        self._out = bytearray(COMMAND_SIZE)
        self._out_view = memoryview(self._out)
        self._out_crc_view = self._out_view[: COMMAND_BODY.size]
        self._fields: tuple = ()  # the newest accepted STATE, unpacked (STATE_BODY order)
        self._last_seq: int | None = None
        self._last_arrival_s = math.nan
        self._cmd_seq = 0
        self._phase = PHASE.NONE
        self._estop = False
        self._reset_pending = False
        self._bad_version_seen: int | None = None
        self._connect_t = 0.0
        n = max(1, int(round(self.rate_hz)))
        self._arrivals = np.full(n, -math.inf)  # ring of valid-state arrival times, s
        self._arrival_i = 0

    # --- lifecycle -------------------------------------------------------------------------

    @property
    def paces_loop(self) -> bool:
        return True

    @property
    def state_timeout_s(self) -> float:
        """The timeout to pass to read_state: timeout_periods robot periods (default 2.5).

        Called right after send_command, it raises less than 3 periods after the last state
        arrived as long as the loop's own work takes under half a period.
        """
        return self.config.timeout_periods * self._period_s

    @property
    def has_truth(self) -> bool:
        """The peer's newest state says it is a simulation (STATUS_SIM): its truth is real."""
        return len(self._fields) > 7 and bool(int(self._fields[7]) & STATUS_SIM)

    def link_stats(self) -> Mapping[str, int | float | bool | str]:
        """Datagram counts since connect() (UdpRobotStats)."""
        return self.stats.as_dict()

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def robot_address(self) -> tuple[str, int]:
        return self._robot

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise DriverError(f"{self._label()}: not connected")
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    def connect(self) -> None:
        """Open the socket, send HELLO until the first valid STATE; check the robot's rate."""
        if self._sock is not None:
            return
        cfg = self.config
        sock, self._robot = open_udp(
            cfg.host, cfg.port, cfg.local_host, cfg.local_port, self._label()
        )
        self._sock = sock
        self._rlist = [sock]
        self._reset_session()
        try:
            self._handshake(sock)
        except BaseException:
            self._close()
            raise

    def disconnect(self) -> None:
        """Send BYE (the robot stops streaming and brakes to rest) and close. Safe twice."""
        if self._sock is None:
            return
        try:
            self._sock.sendto(SessionPacket(BYE, self._cmd_seq).pack(), self._robot)
        except OSError:
            pass  # closing anyway: without commands the robot's watchdog stops it
        self._close()

    # --- the loop's calls ------------------------------------------------------------------

    def read_state(self, timeout_s: float) -> RobotState:
        """The newest valid STATE; waits for one up to timeout_s (DriverTimeout after that).

        Anything queued is drained first: when several states are waiting (the loop was late)
        the newest is returned and the older ones are counted in stats.skipped.
        """
        sock = self._sock
        if sock is None:
            raise DriverError(f"{self._label()}: not connected (call connect())")
        if self._drain(sock) == 0:
            deadline = time.monotonic() + timeout_s
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.stats.timeouts += 1
                    raise DriverTimeout(
                        f"{self._label()}: no valid state within {timeout_s * 1e3:.1f} ms "
                        f"(last state {self.seconds_since_state() * 1e3:.1f} ms ago, "
                        f"seq {self._last_seq}); stats {self.stats.as_dict()}"
                    )
                select.select(self._rlist, [], [], remaining)
                if self._drain(sock):
                    break
        f = self._fields
        return RobotState(
            seq=f[3],
            t_s=f[9],
            x_m=f[10],
            v_mps=f[11],
            f_int_n=f[12],
            f_h_n=f[13],
            truth=f[8],
            fault=f[6],
            surface_x_m=f[14],
        )

    def send_command(self, v_ref_mps: float) -> float:
        """Send the COMMAND answering the newest state; returns the v_ref sent, m/s.

        Sends 0 while the e-stop is asserted, with a pending reset, or for a non-finite
        v_ref; clamps |v_ref| to max_speed_mps.
        """
        sock = self._sock
        if sock is None or self._last_seq is None:
            raise DriverError(f"{self._label()}: no state to answer (call connect())")
        flags = 0
        v = float(v_ref_mps)
        if self._estop:
            flags |= FLAG_ESTOP
            v = 0.0
        if self._reset_pending:
            flags |= FLAG_RESET
            v = 0.0
            self._reset_pending = False
        if not math.isfinite(v):
            v = 0.0
        vmax = self.config.max_speed_mps
        if v > vmax:
            v = vmax
        elif v < -vmax:
            v = -vmax
        self._cmd_seq = seq = (self._cmd_seq + 1) & U32
        COMMAND_BODY.pack_into(
            self._out, 0, MAGIC, VERSION, COMMAND, seq, self._last_seq, flags, self._phase, v
        )
        CRC.pack_into(self._out, COMMAND_BODY.size, zlib.crc32(self._out_crc_view))
        try:
            sock.sendto(self._out, self._robot)
        except OSError:
            self.stats.send_errors += 1
            return v
        self.stats.commands_sent += 1
        return v

    def show(self, phase: int) -> None:
        """The trial phase to send with the following commands (what the prompt shows)."""
        self._phase = int(phase)

    def set_estop(self, asserted: bool) -> None:
        """Assert (or release) the e-stop flag on every following command; v_ref sent is 0."""
        self._estop = bool(asserted)

    def request_reset(self) -> None:
        """Send the reset flag (with v_ref 0) on the next command: clears a latched fault."""
        self._reset_pending = True

    # --- what the robot reported -----------------------------------------------------------

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the newest accepted STATE (None before the first)."""
        return self._last_seq

    @property
    def command_seq(self) -> int:
        """Sequence number of the last COMMAND sent (0 before the first)."""
        return self._cmd_seq

    @property
    def robot_ack_seq(self) -> int:
        """The last command seq the robot had accepted when it sent the newest state."""
        return int(self._fields[4]) if self._fields else 0

    @property
    def robot_status(self) -> int:
        """STATUS_* bits of the newest state."""
        return int(self._fields[7]) if self._fields else 0

    @property
    def robot_v_cmd_mps(self) -> float:
        """The velocity the robot reported applying in the newest state, m/s."""
        return float(self._fields[15]) if self._fields else math.nan

    @property
    def robot_period_s(self) -> float:
        return float(self._fields[5]) * 1e-6 if self._fields else math.nan

    def seconds_since_state(self) -> float:
        """Time since the newest valid state was received, s (inf before the first)."""
        if math.isnan(self._last_arrival_s):
            return math.inf
        return time.monotonic() - self._last_arrival_s

    def link_quality(self, now_s: float | None = None) -> float:
        """Fraction of the expected states (rate_hz per second) received in the last second.

        Over the time since connect() when that is shorter than a second; 0..1.
        """
        now = time.monotonic() if now_s is None else now_s
        window_s = min(1.0, now - self._connect_t)
        if window_s <= 0:
            return 0.0
        got = int(np.count_nonzero(self._arrivals > now - window_s))
        return min(1.0, got / (self.rate_hz * window_s))

    # --- internals -------------------------------------------------------------------------

    def _label(self) -> str:
        return f"UDP robot at {self.config.host}:{self.config.port}"

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self._rlist = []

    def _reset_session(self) -> None:
        self.stats = UdpRobotStats()
        self._fields = ()
        self._last_seq = None
        self._last_arrival_s = math.nan
        self._cmd_seq = 0
        self._reset_pending = False
        self._bad_version_seen = None
        self._arrivals[:] = -math.inf
        self._arrival_i = 0

    def _handshake(self, sock: socket.socket) -> None:
        cfg = self.config
        hello = SessionPacket(HELLO, 0, period_us(self.rate_hz)).pack()
        start = time.monotonic()
        deadline = start + cfg.connect_timeout_s
        resend_at = start
        while self._last_seq is None:
            now = time.monotonic()
            if now >= resend_at:
                try:
                    sock.sendto(hello, self._robot)
                except OSError as exc:
                    raise DriverError(f"{self._label()}: cannot send HELLO: {exc}") from exc
                resend_at = now + _HELLO_RESEND_S
            if now >= deadline:
                hint = (
                    f"the robot speaks protocol version {self._bad_version_seen}, this "
                    f"driver {VERSION}"
                    if self._bad_version_seen is not None
                    else "check the address and that the robot (or `phrilab sim-robot`) runs"
                )
                raise DriverTimeout(
                    f"{self._label()}: no valid state within {cfg.connect_timeout_s:g} s of "
                    f"HELLO ({hint}); stats {self.stats.as_dict()}"
                )
            select.select(self._rlist, [], [], max(0.0, min(resend_at, deadline) - now))
            self._drain(sock)
        robot_period_us = int(self._fields[5])
        ours = 1e6 / self.rate_hz
        if abs(robot_period_us - ours) > 0.01 * ours:
            rate = 1e6 / robot_period_us if robot_period_us else math.inf
            raise DriverError(
                f"{self._label()}: the robot runs at {rate:g} Hz (period {robot_period_us} us), "
                f"the loop expects {self.rate_hz:g} Hz"
            )
        self._connect_t = time.monotonic()

    def _drain(self, sock: socket.socket) -> int:
        """Read every queued datagram; keep the newest valid STATE. Returns states accepted."""
        buf = self._buf
        stats = self.stats
        robot = self._robot
        accepted = 0
        for _ in range(MAX_DRAIN):
            try:
                nbytes, addr = sock.recvfrom_into(buf)
            except BlockingIOError:
                break
            except OSError:
                stats.socket_errors += 1
                continue
            stats.received += 1
            # Fast path: a well-formed STATE; anything else goes through the full check.
            if not (
                nbytes == STATE_SIZE
                and buf[3] == STATE
                and buf[2] == VERSION
                and buf[0:2] == MAGIC
                and zlib.crc32(self._state_crc_view) == CRC.unpack_from(buf, STATE_BODY.size)[0]
            ):
                self._count_reject(nbytes)
                continue
            if addr[0] != robot[0] or addr[1] != robot[1]:
                stats.foreign += 1
                continue
            fields = STATE_BODY.unpack_from(buf)
            seq = fields[3]
            last = self._last_seq
            if last is not None:
                ahead = seq_ahead(seq, last)
                if ahead <= 0:
                    stats.stale += 1
                    continue
                stats.lost += ahead - 1
            if accepted:
                stats.skipped += 1
            accepted += 1
            stats.valid += 1
            self._last_seq = seq
            self._fields = fields
            t = time.monotonic()
            self._last_arrival_s = t
            i = self._arrival_i
            self._arrivals[i] = t
            self._arrival_i = (i + 1) % self._arrivals.size
        return accepted

    def _count_reject(self, nbytes: int) -> None:
        reason = packet_error(self._buf, nbytes)
        if reason is None:
            reason = "wrong_type"  # a valid packet, but not a STATE
        elif reason == "bad_version":
            self._bad_version_seen = int(self._buf[2])
        setattr(self.stats, reason, getattr(self.stats, reason) + 1)


__all__ = [
    "DEFAULT_PORT",
    "TIMEOUT_PERIODS",
    "UdpRobot",
    "UdpRobotConfig",
    "UdpRobotStats",
    "parse_udp_url",
]
