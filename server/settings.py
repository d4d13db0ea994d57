"""The station's configuration, in one place: one nested settings tree from the environment
(`PHRILAB_*`), a `.env` file and the CLI's flags, and the factory of the controller's config.

Precedence, highest first: keyword overrides (what the CLI passes), environment variables,
the `.env` file in the working directory, the defaults. A nested setting's variable joins
its path with `__`; a section may also be given whole as JSON:

    PHRILAB_RATE_HZ=1000 PHRILAB_ROBOT=udp://192.168.0.10:30200 phrilab serve
    PHRILAB_SAFETY__V_MAX_MPS=0.2 PHRILAB_SIM__PARTICIPANT=fast phrilab serve --x-max 0.3
    PHRILAB_TRIAL='{"timeout_s": 60}' phrilab serve

The controller's sections are the controller's own dataclasses, validated by constructing
them (their defaults and bounds are defined there, once): `sim` (controller.config.SimSettings),
`safety` (controller.safety.SafetyLimits), `trial` (controller.trial.TrialSettings), `loop`
(controller.loop.LoopSettings). `controller_config(settings)` builds the controller's
ControllerConfig from them; the settings are refused unless the controller would accept it.
Nothing is built at import time: callers (the CLI, the app factory, tests) call
`get_settings(...)`. docs/server.md ("Configuration") lists every setting.
"""

from __future__ import annotations

import dataclasses
import os
import socket
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final

from dotenv import dotenv_values
from pydantic import (
    BeforeValidator,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import ErrorDetails
from pydantic_settings import BaseSettings, SettingsConfigDict

from controller.config import SUPPORTED_RATES_HZ, ControllerConfig, SimSettings
from controller.endpoints import parse_endpoint
from controller.errors import InputError
from controller.loop import LoopSettings
from controller.safety import SafetyLimits
from controller.trial import TrialSettings

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

RATES_HZ: Final = SUPPORTED_RATES_HZ
"""Loop rates the controller supports (paper: 500 Hz; designed for 1 kHz)."""

DATABASE_FILE: Final = "phrilab.db"
"""Name of the SQLite file inside `data_dir` when no database URL is given."""

ENV_PREFIX: Final = "PHRILAB_"
NESTED: Final = "__"
"""Joins a nested setting's path in its variable: PHRILAB_SAFETY__V_MAX_MPS."""

_CONTROLLER: Final = ControllerConfig()
"""The controller's defaults: the settings that reach it take theirs from here."""


def _known_fields(cls: type[DataclassInstance]) -> Callable[[object], object]:
    """A before-validator refusing keys `cls` does not have (a misspelt limit must not be
    ignored silently)."""
    names = [f.name for f in dataclasses.fields(cls)]

    def check(raw: object) -> object:
        if isinstance(raw, Mapping):
            unknown = sorted(str(key) for key in raw if key not in names)
            if unknown:
                raise ValueError(f"unknown setting {unknown[0]!r} (known: {', '.join(names)})")
        return raw

    return check


SimSection = Annotated[SimSettings, BeforeValidator(_known_fields(SimSettings))]
SafetySection = Annotated[SafetyLimits, BeforeValidator(_known_fields(SafetyLimits))]
TrialSection = Annotated[TrialSettings, BeforeValidator(_known_fields(TrialSettings))]
LoopSection = Annotated[LoopSettings, BeforeValidator(_known_fields(LoopSettings))]


def _port_in_range(port: int, what: str) -> int:
    if not 1 <= port <= 65535:
        raise ValueError(f"{what} {port} is outside 1..65535")
    return port


class Settings(BaseSettings):
    """Everything a station runs with. Variables are `PHRILAB_<FIELD>`, nested ones
    `PHRILAB_<SECTION>__<FIELD>`; units are in the names (docs/server.md lists them all)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=NESTED,
        env_file=".env",
        env_file_encoding="utf-8",
        extra="ignore",  # a .env file may hold other tools' variables
    )

    # --- the server
    data_dir: Path = _CONTROLLER.data_dir
    """Where the database file, trial logs, models and the controller's config file live."""

    database_url: str = ""
    """SQLAlchemy URL; empty means the SQLite file `phrilab.db` inside `data_dir`.
    `postgresql://` URLs are accepted (psycopg 3 is used)."""

    host: str = "127.0.0.1"
    """Address the HTTP server binds to; loopback only unless told otherwise."""

    port: int = 8000
    """HTTP port of the experiment server."""

    viser_port: int = 8080
    """Port of the live view (viser)."""

    operator_token: SecretStr | None = None
    """Bearer token of the operator console; generated at start-up when unset."""

    max_body_bytes: int = 16 * 1024 * 1024
    """Largest HTTP request body accepted, bytes (model uploads are the largest)."""

    model_floor: float = Field(default=0.8, ge=0.0, le=1.0)
    """The model gate's floor: the lowest per-class accuracy (processed labels, held-out
    recordings) at which a model is activated without the operator's reason, 0-1."""

    station: str = Field(default_factory=socket.gethostname)
    """This station's name (sessions record where they ran); the host name by default."""

    lsl: bool = False
    """Publish the controller's records and trial events as Lab Streaming Layer streams
    (`phrilab`, `phrilab-events`; docs/lsl.md), for LabRecorder beside other devices."""

    # --- the controller (controller.config.ControllerConfig)
    robot: str = _CONTROLLER.robot
    """`sim` (in-process plant), `udp://HOST:PORT` (a UDP robot peer) or `franka://HOST`
    (a Franka arm through libfranka, docs/robots.md)."""

    sensors: str = _CONTROLLER.sensors
    """`sim` (forces in the robot's state) or `netft://HOST_INT,HOST_H` (two Net F/T boxes,
    each `HOST[:PORT]`; `netft://A,netft://B` is read the same way)."""

    rate_hz: int = int(_CONTROLLER.rate_hz)
    """Control-loop rate, Hz: 500 (paper) or 1000."""

    time_scale: float = _CONTROLLER.time_scale
    """Simulated robot only: run the simulation this much faster than real time (0.1-50)."""

    realtime: bool = _CONTROLLER.realtime
    """The controller asks the OS for CPU affinity, FIFO priority and locked memory, and the
    server's prompt path for FIFO priority."""

    sim: SimSection = _CONTROLLER.sim
    """The simulated robot: material, participant, seed, surface_m, rpm."""

    safety: SafetySection = _CONTROLLER.limits
    """The safety layer's limits (velocity, acceleration, force, workspace, passivity)."""

    trial: TrialSection = _CONTROLLER.trial
    """The trial lifecycle: target depth (a protocol's own overrides it), timeouts, homing."""

    loop: LoopSection = _CONTROLLER.loop
    """What a station may tune in the loop: buffers, FOAC memory, force deadband."""

    @field_validator("rate_hz")
    @classmethod
    def _rate_supported(cls, rate_hz: int) -> int:
        if rate_hz not in RATES_HZ:
            rates = " or ".join(f"{r:g}" for r in RATES_HZ)
            raise ValueError(f"rate_hz must be {rates}, not {rate_hz}")
        return rate_hz

    @field_validator("port", "viser_port")
    @classmethod
    def _port_valid(cls, port: int) -> int:
        return _port_in_range(port, "port")

    @field_validator("robot")
    @classmethod
    def _robot_trimmed(cls, robot: str) -> str:
        return robot.strip()  # checked by the controller's registry (_controller_accepts)

    @field_validator("sensors")
    @classmethod
    def _sensors_trimmed(cls, sensors: str) -> str:
        return ",".join(part.strip() for part in sensors.split(","))

    @field_validator("max_body_bytes")
    @classmethod
    def _body_limit_positive(cls, max_body_bytes: int) -> int:
        if max_body_bytes <= 0:
            raise ValueError(f"max_body_bytes must be positive, not {max_body_bytes}")
        return max_body_bytes

    @field_validator("station")
    @classmethod
    def _station_named(cls, station: str) -> str:
        station = station.strip()
        if not 1 <= len(station) <= 128:
            raise ValueError(f"station must be a name of 1-128 characters, not {station!r}")
        return station

    @field_validator("operator_token")
    @classmethod
    def _token_not_blank(cls, token: SecretStr | None) -> SecretStr | None:
        if token is not None and not token.get_secret_value().strip():
            return None  # an empty PHRILAB_OPERATOR_TOKEN= line means "generate one"
        return token

    @model_validator(mode="after")
    def _default_database(self) -> Settings:
        if not self.database_url.strip():
            self.database_url = sqlite_url(self.data_dir / DATABASE_FILE)
        return self

    @model_validator(mode="after")
    def _controller_accepts(self) -> Settings:
        controller_config(self)  # the controller's checks: robot, sensors, rate, time scale
        return self

    @property
    def robot_endpoint(self) -> tuple[str, int] | None:
        """(host, port) of the UDP robot peer; None for the simulation and a Franka robot."""
        return None if not self.robot.startswith("udp://") else parse_endpoint(self.robot)

    @property
    def sensor_endpoints(self) -> list[tuple[str, int]]:
        """(host, port) of each Net F/T box (F_int first); empty for the simulation."""
        if self.sensors == "sim":
            return []
        from controller.drivers.netft import parse_netft_url

        return [(box.host, box.port) for box in parse_netft_url(self.sensors)]


def controller_config(settings: Settings) -> ControllerConfig:
    """The controller's configuration for this station (the supervisor hands it over as
    DATA/controller.json); InputError naming the field the controller refuses."""
    return ControllerConfig(
        data_dir=Path(settings.data_dir).resolve(),
        robot=settings.robot,
        sensors=settings.sensors,
        rate_hz=float(settings.rate_hz),
        time_scale=settings.time_scale,
        realtime=settings.realtime,
        sim=settings.sim,
        limits=settings.safety,
        trial=settings.trial,
        loop=settings.loop,
    )


def sqlite_url(path: Path) -> str:
    """SQLAlchemy URL of a SQLite file, with an absolute path (cwd changes do not move it)."""
    return "sqlite:///" + str(path.expanduser().resolve())


# ---------------------------------------------------------------------------- the tree's leaves


def _sections() -> dict[str, type[DataclassInstance]]:
    """Section name -> the controller's dataclass it is validated as."""
    out: dict[str, type[DataclassInstance]] = {}
    for name, info in Settings.model_fields.items():
        kind = info.annotation
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            out[name] = kind
    return out


def setting_paths() -> Iterator[str]:
    """Every leaf of the tree, as its dotted path: `port`, `safety.v_max_mps`, ..."""
    sections = _sections()
    for name in Settings.model_fields:
        if name in sections:
            yield from (f"{name}.{f.name}" for f in dataclasses.fields(sections[name]))
        else:
            yield name


def env_var(path: str) -> str:
    """The environment variable of a setting: `safety.v_max_mps` -> PHRILAB_SAFETY__V_MAX_MPS."""
    return ENV_PREFIX + path.upper().replace(".", NESTED)


def setting_default(path: str) -> object:
    """A setting's default (the station's host name for `station`)."""
    name, _, leaf = path.partition(".")
    default = Settings.model_fields[name].get_default(call_default_factory=True)
    return getattr(default, leaf) if leaf else default


def nested(flat: Mapping[str, object]) -> dict[str, Any]:
    """{"safety.v_max_mps": 0.2, "port": 80} -> {"safety": {"v_max_mps": 0.2}, "port": 80}."""
    out: dict[str, Any] = {}
    for path, value in flat.items():
        name, _, leaf = path.partition(".")
        if leaf:
            out.setdefault(name, {})[leaf] = value
        else:
            out[name] = value
    return out


# ---------------------------------------------------------------------------- the factory


def _unknown_sections(variables: Mapping[str, str | None]) -> list[str]:
    """Nested PHRILAB_ variables whose section does not exist (PHRILAB_SAFTEY__V_MAX_MPS)."""
    sections = _sections()
    return sorted(
        key
        for key in variables
        if key.upper().startswith(ENV_PREFIX)
        and NESTED in key[len(ENV_PREFIX) :]
        and key[len(ENV_PREFIX) :].split(NESTED)[0].lower() not in sections
    )


def _problem(err: ErrorDetails) -> str:
    where = ".".join(str(p) for p in err["loc"])
    error = err.get("ctx", {}).get("error")
    what = str(error) if err["type"] == "value_error" and error is not None else err["msg"]
    return what if not where or what.startswith(where) else f"{where}: {what}"


def get_settings(**overrides: Any) -> Settings:
    """Settings from the environment and `.env`, with `overrides` on top (a section as a dict
    of some of its fields: `safety={"v_max_mps": 0.2}`; the rest come from below).

    Overrides that are None are ignored, so a CLI can pass every flag and let unset ones fall
    through. Raises InputError naming each invalid setting.
    """
    given = {key: value for key, value in overrides.items() if value is not None}
    unknown = sorted(set(given) - set(Settings.model_fields))
    if unknown:
        raise InputError(f"unknown setting(s): {', '.join(unknown)}")
    env_file = Path(str(Settings.model_config.get("env_file")))
    dotenv = dotenv_values(env_file) if env_file.is_file() else {}
    misspelt = _unknown_sections({**os.environ, **dotenv})
    if misspelt:
        raise InputError(
            f"unknown setting(s): {', '.join(misspelt)} (the sections are "
            f"{', '.join(_sections())}: {env_var('safety.v_max_mps')}, ...)"
        )
    try:
        return Settings(**given)
    except ValidationError as exc:
        problems = "; ".join(_problem(err) for err in exc.errors())
        raise InputError(f"invalid settings: {problems}") from None
