"""The station's settings, in one place: environment (`PHRILAB_*`), a `.env` file, CLI flags.

Precedence, highest first: keyword overrides (what the CLI passes), environment variables,
the `.env` file in the working directory, the defaults below. Nothing is built at import
time: callers (the CLI, the app factory, tests) call `get_settings(...)`.

    PHRILAB_RATE_HZ=1000 PHRILAB_ROBOT=udp://192.168.0.10:30200 phrilab serve
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from pydantic import SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from controller.config import SUPPORTED_RATES_HZ
from controller.drivers.registry import robot_kind
from controller.endpoints import parse_endpoint
from controller.errors import InputError

RATES_HZ = SUPPORTED_RATES_HZ
"""Loop rates the controller supports (paper: 500 Hz; designed for 1 kHz)."""

DATABASE_FILE = "phrilab.db"
"""Name of the SQLite file inside `data_dir` when no database URL is given."""

NETFT_DEFAULT_PORT = 49152
"""ATI Net F/T RDT port (UDP)."""

_HOST = r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?)"
_NETFT_RE = re.compile(rf"^netft://{_HOST}(:(?P<port>[0-9]{{1,5}}))?$")


def _port_in_range(port: int, what: str) -> int:
    if not 1 <= port <= 65535:
        raise ValueError(f"{what} {port} is outside 1..65535")
    return port


class Settings(BaseSettings):
    """Everything a station needs to start. Environment variables are `PHRILAB_<FIELD>`."""

    model_config = SettingsConfigDict(
        env_prefix="PHRILAB_",
        env_file=".env",
        env_file_encoding="utf-8",
        extra="ignore",  # a .env file may hold other tools' variables
    )

    data_dir: Path = Path("./data")
    """Where the database file, trial logs and models live."""

    database_url: str = ""
    """SQLAlchemy URL; empty means the SQLite file `phrilab.db` inside `data_dir`.
    `postgresql://` URLs are accepted (psycopg 3 is used)."""

    host: str = "127.0.0.1"
    """Address the HTTP server binds to; loopback only unless told otherwise."""

    port: int = 8000
    """HTTP port of the experiment server."""

    viser_port: int = 8080
    """Port of the live view (viser)."""

    robot: str = "sim"
    """`sim` (in-process plant), `udp://HOST:PORT` (a UDP robot peer) or `franka://HOST`
    (a Franka arm through libfranka, docs/robots.md)."""

    sensors: str = "sim"
    """`sim`, or one or two comma-separated `netft://HOST[:PORT]` URLs (F_int first, then F_h)."""

    rate_hz: int = 500
    """Control-loop rate, Hz: 500 (paper) or 1000."""

    operator_token: SecretStr | None = None
    """Bearer token of the operator console; generated at start-up when unset."""

    max_body_bytes: int = 16 * 1024 * 1024
    """Largest HTTP request body accepted, bytes (model uploads are the largest)."""

    @field_validator("rate_hz")
    @classmethod
    def _rate_supported(cls, rate_hz: int) -> int:
        if rate_hz not in RATES_HZ:
            raise ValueError(f"rate_hz must be 500 or 1000, not {rate_hz}")
        return rate_hz

    @field_validator("port", "viser_port")
    @classmethod
    def _port_valid(cls, port: int) -> int:
        return _port_in_range(port, "port")

    @field_validator("robot")
    @classmethod
    def _robot_valid(cls, robot: str) -> str:
        robot = robot.strip()
        try:
            robot_kind(robot)  # the controller's driver registry: one definition of a robot URL
        except InputError as exc:
            raise ValueError(str(exc)) from None
        return robot

    @field_validator("sensors")
    @classmethod
    def _sensors_valid(cls, sensors: str) -> str:
        sensors = sensors.strip()
        if sensors == "sim":
            return sensors
        urls = [u.strip() for u in sensors.split(",")]
        if not 1 <= len(urls) <= 2 or any(_NETFT_RE.match(u) is None for u in urls):
            raise ValueError(
                f"sensors must be 'sim' or one or two netft://HOST[:PORT] URLs, not {sensors!r}"
            )
        for url in urls:
            parse_endpoint(url)
        return ",".join(urls)

    @field_validator("max_body_bytes")
    @classmethod
    def _body_limit_positive(cls, max_body_bytes: int) -> int:
        if max_body_bytes <= 0:
            raise ValueError(f"max_body_bytes must be positive, not {max_body_bytes}")
        return max_body_bytes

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

    @property
    def robot_endpoint(self) -> tuple[str, int] | None:
        """(host, port) of the UDP robot peer; None for the simulation and a Franka robot."""
        return None if not self.robot.startswith("udp://") else parse_endpoint(self.robot)

    @property
    def sensor_endpoints(self) -> list[tuple[str, int]]:
        """(host, port) of each Net F/T sensor (F_int first); empty for the simulation."""
        return [] if self.sensors == "sim" else [parse_endpoint(u) for u in self.sensors.split(",")]


def sqlite_url(path: Path) -> str:
    """SQLAlchemy URL of a SQLite file, with an absolute path (cwd changes do not move it)."""
    return "sqlite:///" + str(path.expanduser().resolve())


def get_settings(**overrides: Any) -> Settings:
    """Settings from the environment and `.env`, with `overrides` on top.

    Overrides that are None are ignored, so a CLI can pass every flag and let unset ones fall
    through. Raises InputError naming each invalid setting.
    """
    given = {key: value for key, value in overrides.items() if value is not None}
    unknown = sorted(set(given) - set(Settings.model_fields))
    if unknown:
        raise InputError(f"unknown setting(s): {', '.join(unknown)}")
    try:
        return Settings(**given)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or 'settings'}: {err['msg']}"
            for err in exc.errors()
        )
        raise InputError(f"invalid settings: {problems}") from None
