"""The controller's configuration: one typed, validated `ControllerConfig`, and its JSON file.

    phrilab controller --config station.json               # the file
    phrilab controller --config station.json --rate 1000   # flags override the file

A station (the server, from its settings) builds the config and hands it over as a file:

    cfg = ControllerConfig(
        data_dir=Path("data"),
        robot="udp://10.0.0.5:7600",
        rate_hz=1000.0,
        limits=SafetyLimits(v_max_mps=0.2),
        trial=TrialSettings(target_depth_m=0.01),
        sim=SimSettings(participant="fast"),
    )
    save_config(cfg, path)               # JSON: every field spelled out, nested as below
    cfg = load_config(path)              # InputError naming the field of any problem
    config_from_dict(raw) / config_to_dict(cfg)   # the same without a file

The file is the dataclasses as JSON objects (`config_to_dict`): top-level fields, and the
nested objects "sim" (SimSettings), "limits" (controller.safety.SafetyLimits), "trial"
(controller.trial.TrialSettings) and "loop" (controller.loop.LoopSettings). Any field may be
left out (its default applies); an unknown key or a bad value is refused, naming its path
("limits.v_max_mps: ..."). Units are in the field names.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from controller.admittance import SUPPORTED_RATES_HZ, check_rate
from controller.drivers.registry import robot_kind, sensors_kind
from controller.drivers.sim import PARTICIPANTS, SimRobotConfig
from controller.errors import InputError
from controller.loop import LoopConfig, LoopSettings
from controller.safety import SafetyLimits
from controller.trial import TrialSettings

__all__ = [
    "SUPPORTED_RATES_HZ",
    "ControllerConfig",
    "SimSettings",
    "check_rate",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "save_config",
]

T = TypeVar("T")
_SIM = SimRobotConfig()  # the simulated robot's defaults, defined with it


@dataclass(frozen=True)
class SimSettings:
    """The simulated robot (robot "sim"): workpiece, participant, drill."""

    material: str = _SIM.material  # a controller.sim material name or file
    participant: str = _SIM.participant  # one of PARTICIPANTS: drawn with `seed`, or the fast one
    seed: int = _SIM.seed  # the population draw
    surface_m: float = _SIM.surface_m  # workpiece surface along X, m
    rpm: float = _SIM.rpm  # spindle speed, rev/min

    def __post_init__(self) -> None:
        if self.participant not in PARTICIPANTS:
            raise InputError(
                f"participant: {self.participant!r} is not one of {', '.join(PARTICIPANTS)}"
            )
        if not math.isfinite(self.surface_m):
            raise InputError(f"surface_m must be finite, got {self.surface_m!r}")
        if not (math.isfinite(self.rpm) and self.rpm > 0):
            raise InputError(f"rpm must be > 0, got {self.rpm!r}")
        if not self.material:
            raise InputError("material must be a material name or file")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything `phrilab controller` runs with; validated when made."""

    data_dir: Path = Path("data")  # trial logs, channel key and socket, stream name
    robot: str = "sim"  # a registered robot URL: sim | udp://HOST:PORT
    sensors: str = "sim"  # sim (forces in the robot's state) | netft://HOST_INT,HOST_H
    rate_hz: float = 500.0  # loop rate, one of SUPPORTED_RATES_HZ
    time_scale: float = 1.0  # sim only: run the simulated robot this much faster
    realtime: bool = True  # ask the OS for affinity, FIFO priority, locked memory
    warm_cache: bool = True  # the classifier's dry run before each cycle (controller.timer)
    max_cycles: int = 0  # stop after this many cycles (benchmarks); 0 = run until told
    status_period_s: float = 0.1  # how often the stream's status block is rewritten, s
    sim: SimSettings = field(default_factory=SimSettings)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    trial: TrialSettings = field(default_factory=TrialSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """InputError naming the field of the first problem."""
        try:
            check_rate(self.rate_hz)
        except InputError as exc:
            raise InputError(f"rate_hz: {exc}") from None
        if not (math.isfinite(self.time_scale) and 0.1 <= self.time_scale <= 50):
            raise InputError(f"time_scale must be 0.1-50, got {self.time_scale}")
        for name, check in (("robot", robot_kind), ("sensors", sensors_kind)):
            try:
                check(getattr(self, name))
            except InputError as exc:
                raise InputError(f"{name}: {exc}") from None
        robot = robot_kind(self.robot)
        if robot.requires is not None:
            robot.requires(self.robot, self)
        if self.time_scale != 1.0 and not robot.simulated:
            raise InputError("time_scale only applies to the simulated robot")
        if not (isinstance(self.max_cycles, int) and self.max_cycles >= 0):
            raise InputError(f"max_cycles must be an integer >= 0, got {self.max_cycles!r}")
        if not (math.isfinite(self.status_period_s) and 0.01 <= self.status_period_s <= 10):
            raise InputError(f"status_period_s must be 0.01-10 s, got {self.status_period_s}")

    def loop_config(self) -> LoopConfig:
        """The control loop's configuration."""
        return LoopConfig(
            rate_hz=self.rate_hz, settings=self.loop, limits=self.limits, trial=self.trial
        )


def config_to_dict(cfg: ControllerConfig) -> dict[str, Any]:
    """The config as plain JSON values (what `save_config` writes)."""
    out = dataclasses.asdict(cfg)
    out["data_dir"] = str(cfg.data_dir)
    return out


def config_from_dict(raw: Any, where: str = "controller config") -> ControllerConfig:
    """A config from plain JSON values; InputError naming the path of an unknown key or a
    bad value (fields left out take their defaults)."""
    return _build(ControllerConfig, raw, where)


def save_config(cfg: ControllerConfig, path: str | Path, *, mode: int = 0o600) -> None:
    """Write the config as JSON (every field), whole or not at all, with permission bits `mode`
    (by default only its owner may read or change the station's limits)."""
    p = Path(path)
    text = json.dumps(config_to_dict(cfg), indent=2) + "\n"
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, mode)  # exactly `mode`, whatever the umask
        os.replace(tmp, p)  # a reader sees the old file or the new one, never half of one
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_config(path: str | Path) -> ControllerConfig:
    """Read a config file; InputError naming the file and the field of any problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read controller config {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not UTF-8 text") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON: {exc}") from None
    return config_from_dict(raw, where=str(p))


def _build(cls: type[T], raw: Any, where: str) -> T:
    """A (nested) dataclass from a JSON object, field by field: unknown keys refused, each
    value converted strictly to its field's type, the class's own checks named by path."""
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise InputError(f"{where}: unknown setting {unknown[0]!r} (known: {', '.join(names)})")
    values: dict[str, Any] = {}
    for name in names:
        if name not in raw:
            continue
        kind, path = hints[name], f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(kind):
            values[name] = _build(kind, raw[name], path)  # type: ignore[arg-type]
            continue
        try:
            value = msgspec.convert(raw[name], str if kind is Path else kind, strict=True)
        except msgspec.ValidationError as exc:
            raise InputError(f"{path}: {exc}") from None
        values[name] = Path(value) if kind is Path else value
    try:
        return cls(**values)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
