"""The driver interfaces: what the loop needs from a robot and from force sensors.

A robot driver delivers one `RobotState` per cycle and takes one velocity command, returning
what it really sent (after its own limits): that is what the record holds. Drivers whose
robot streams state at its own rate (the UDP peer, KUKA FRI) block in `read_state` until the
next packet: those packets are the loop's clock. What a driver may offer beyond that has a
default here (`state_timeout_s`, `link_stats`, `drilling_force_n`), so the loop never probes
for it. Drivers are context managers; controller.drivers.registry picks one by URL scheme.
"""

from __future__ import annotations

import socket
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType

from controller.subtask import UNKNOWN


class DriverError(Exception):
    """The device failed: link lost, fault reported, bad packet stream."""


class DriverTimeout(DriverError):
    """No state arrived within the timeout."""


def open_udp(
    host: str, port: int, local_host: str, local_port: int, label: str
) -> tuple[socket.socket, tuple[str, int]]:
    """A non-blocking IPv4 UDP socket bound locally, and the device's resolved address."""
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise DriverError(f"{label}: cannot resolve host {host!r}: {exc}") from exc
    ip, resolved_port = infos[0][4][:2]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((local_host, local_port))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise DriverError(f"{label}: cannot open the UDP socket: {exc}") from exc
    return sock, (str(ip), int(resolved_port))


@dataclass(slots=True)
class RobotState:
    """What the robot reports once per cycle, along the drilling axis X (robot frame).

    Forces are filled by robots that carry the sensors (the simulation); a robot driver used
    with separate force-sensor drivers leaves them NaN and the loop fills them in.
    """

    seq: int  # robot's packet sequence number
    t_s: float  # robot clock, s
    x_m: float
    v_mps: float
    f_int_n: float = float("nan")  # interaction force F_int, N
    f_h_n: float = float("nan")  # human force F_h, N
    truth: int = UNKNOWN  # ground-truth subtask (simulation only)
    fault: int = 0  # the robot's latched fault, a RobotFault code (0 = none)
    surface_x_m: float = float("nan")  # workpiece surface position if the robot knows it


STATE_TIMEOUT_PERIODS = 2.5
"""Default `state_timeout_s`, in loop periods: a robot that stops streaming faults in < 3."""


class RobotDriver(ABC):
    """A robot commanded in velocity along X."""

    rate_hz: float

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def read_state(self, timeout_s: float) -> RobotState:
        """The next state; raises DriverTimeout when none arrives within timeout_s."""

    @abstractmethod
    def send_command(self, v_ref_mps: float) -> float:
        """Command a velocity; returns what was really sent (after the driver's own limits)."""

    @abstractmethod
    def disconnect(self) -> None: ...

    def show(self, phase: int) -> None:  # noqa: B027 (optional hook)
        """The trial phase the participant's prompt shows now (a simulated participant watches
        it; a real robot may log it). Called every cycle before `send_command`."""

    def set_estop(self, on: bool) -> None:  # noqa: B027 (optional hook)
        """Assert or release an e-stop on the robot side too, where the robot has one."""

    def request_reset(self) -> None:  # noqa: B027 (optional hook)
        """Ask the robot to clear its own latched faults (with a zero command)."""

    def between_cycles(self) -> None:  # noqa: B027 (optional hook)
        """Called after each cycle has closed, before the wait for the next one: work that a
        real robot does on its own hardware during the period (the simulated plant moves
        here), kept out of the cycle's deadline."""

    @property
    def paces_loop(self) -> bool:
        """True when read_state blocks until the robot's next packet (the robot is the clock)."""
        return False

    @property
    def state_timeout_s(self) -> float:
        """How long a robot-paced loop waits for the next state before it faults, s."""
        return STATE_TIMEOUT_PERIODS / self.rate_hz

    @property
    def has_truth(self) -> bool:
        """True when the states carry a simulation's ground-truth subtask (RobotState.truth):
        only then may the oracle source steer a trial."""
        return False

    @property
    def reconnects_on_reset(self) -> bool:
        """True when `request_reset` also re-opens a lost link (a robot whose state stopped
        arriving comes back only on the operator's reset); else the link returns by itself."""
        return False

    def link_stats(self) -> Mapping[str, int | float | bool | str] | None:
        """Counts the driver keeps about its link (packets, losses, ...), None without one."""
        return None

    def __enter__(self) -> RobotDriver:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()


@dataclass(slots=True)
class ForceReading:
    """One force/torque sample in the sensor frame: N and N m, after bias removal."""

    seq: int
    fx_n: float
    fy_n: float
    fz_n: float
    tx_nm: float
    ty_nm: float
    tz_nm: float
    status: int = 0


class ForceSensor(ABC):
    """A 6-axis force/torque sensor."""

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def read(self) -> ForceReading:
        """The newest sample (non-blocking once streaming); raises DriverError when stale."""

    @abstractmethod
    def tare(self) -> None:
        """Zero the sensor at its current load (software bias)."""

    def tolerate_age_s(self, age_s: float) -> None:  # noqa: B027 (optional hook)
        """A robot-paced loop reads the sensor once per robot state: a reading may be this
        old (s) before it counts as stale (else a slow robot state faults the sensors first,
        under the wrong name)."""

    def drilling_force_n(self, reading: ForceReading) -> float:
        """The force along the robot's drilling axis +X of a reading, N (default: Fz)."""
        return reading.fz_n

    @abstractmethod
    def disconnect(self) -> None: ...

    def __enter__(self) -> ForceSensor:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()
