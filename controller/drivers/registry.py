"""Which driver a URL names: robots and force sensors registered by URL scheme.

    ROBOTS["udp"].check("udp://10.0.0.5:7600")      # InputError naming the problem, or None
    robot = make_robot(config)                      # config.robot's scheme picks the driver

A new robot plugs in by one registration (its module imported lazily by `build`):

    register_robot(DriverKind("franka", "franka://HOST", check=..., build=..., requires=...))

"sim" (no "://") names the in-process simulation: for robots the simulated plant, for
sensors "the forces come in the robot's state" (no sensor drivers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, TypeVar

from controller.drivers.base import ForceSensor, RobotDriver
from controller.endpoints import split_url
from controller.errors import InputError

if TYPE_CHECKING:
    from controller.config import ControllerConfig

D = TypeVar("D")
Sensors = tuple[ForceSensor, ForceSensor] | None
"""(interaction F_int, human F_h) sensors, or None when the robot's state carries both."""


@dataclass(frozen=True)
class DriverKind(Generic[D]):
    """One registered driver: its URL scheme, a usage line for messages, a URL check that
    raises InputError naming the problem, and the builder from the controller's config."""

    scheme: str
    usage: str
    check: Callable[[str], None]
    build: Callable[[str, ControllerConfig], D]
    simulated: bool = False  # runs on the controller's own clock (a time scale applies)
    requires: Callable[[str, ControllerConfig], None] | None = None
    """What the driver needs of the rest of the config (a rate, sensors); InputError naming it."""


ROBOTS: dict[str, DriverKind[RobotDriver]] = {}
SENSORS: dict[str, DriverKind[Sensors]] = {}


def register_robot(kind: DriverKind[RobotDriver]) -> None:
    ROBOTS[kind.scheme] = kind


def register_sensors(kind: DriverKind[Sensors]) -> None:
    SENSORS[kind.scheme] = kind


def _find(table: dict[str, DriverKind[D]], url: str, what: str) -> DriverKind[D]:
    scheme = split_url(url)[0] if isinstance(url, str) else ""
    kind = table.get(scheme)
    if kind is None:
        known = ", ".join(k.usage for k in table.values())
        raise InputError(f"unknown {what} {url!r} ({known})")
    return kind


def robot_kind(url: str) -> DriverKind[RobotDriver]:
    """The robot driver a URL names, its URL checked; InputError naming the problem."""
    kind = _find(ROBOTS, url, "robot")
    kind.check(url)
    return kind


def sensors_kind(url: str) -> DriverKind[Sensors]:
    """The force-sensor driver a URL names, its URL checked; InputError naming the problem."""
    kind = _find(SENSORS, url, "sensors")
    kind.check(url)
    return kind


def make_robot(cfg: ControllerConfig) -> RobotDriver:
    return robot_kind(cfg.robot).build(cfg.robot, cfg)


def make_sensors(cfg: ControllerConfig) -> Sensors:
    return sensors_kind(cfg.sensors).build(cfg.sensors, cfg)


# --- the drivers phrilab ships --------------------------------------------------------------


def _check_sim(url: str) -> None:
    if url.strip().lower() != "sim":
        raise InputError(f"{url!r}: the simulation takes no address (write sim)")


def _sim_robot(url: str, cfg: ControllerConfig) -> RobotDriver:
    from controller.drivers.sim import SimRobot, SimRobotConfig

    sim = cfg.sim
    return SimRobot(
        SimRobotConfig(
            rate_hz=cfg.rate_hz,
            material=sim.material,
            rpm=sim.rpm,
            surface_m=sim.surface_m,
            participant=sim.participant,
            seed=sim.seed,
        )
    )


def _check_udp(url: str) -> None:
    from controller.drivers.udp import parse_udp_url

    parse_udp_url(url)


def _udp_robot(url: str, cfg: ControllerConfig) -> RobotDriver:
    from controller.drivers.udp import UdpRobot, parse_udp_url

    return UdpRobot(parse_udp_url(url, rate_hz=cfg.rate_hz))


def _no_sensors(url: str, cfg: ControllerConfig) -> Sensors:
    return None


def _check_netft(url: str) -> None:
    from controller.drivers.netft import parse_netft_url

    parse_netft_url(url)


def _netft_sensors(url: str, cfg: ControllerConfig) -> Sensors:
    from controller.drivers.netft import NetFTSensor, parse_netft_url

    inter, human = parse_netft_url(url)
    return NetFTSensor(inter), NetFTSensor(human)


def _check_franka(url: str) -> None:
    from controller.drivers.franka import parse_franka_url

    parse_franka_url(url)


def _franka_robot(url: str, cfg: ControllerConfig) -> RobotDriver:
    from controller.drivers.franka import FrankaRobot, parse_franka_url

    return FrankaRobot(parse_franka_url(url))


def _franka_requires(url: str, cfg: ControllerConfig) -> None:
    from controller.drivers.franka import RATE_HZ, parse_franka_url

    if cfg.rate_hz != RATE_HZ:
        raise InputError(f"rate_hz: the Franka robot runs at {RATE_HZ:g} Hz, use --rate 1000")
    if cfg.sensors == "sim" and parse_franka_url(url).forces != "estimate":
        raise InputError(
            "sensors: a Franka robot needs --sensors netft://HOST_INT,HOST_H, or "
            "forces=estimate in its URL for its own (lower-quality) force estimate"
        )


register_robot(DriverKind("sim", "sim", _check_sim, _sim_robot, simulated=True))
register_robot(DriverKind("udp", "udp://HOST:PORT", _check_udp, _udp_robot))
register_robot(
    DriverKind("franka", "franka://HOST", _check_franka, _franka_robot, requires=_franka_requires)
)
register_sensors(DriverKind("sim", "sim", _check_sim, _no_sensors, simulated=True))
register_sensors(DriverKind("netft", "netft://HOST,HOST", _check_netft, _netft_sensors))
