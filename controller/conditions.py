"""Admittance conditions as data: controller type, mass, and a schedule for m, b and alpha.

A condition file (JSON, or TOML with a [[conditions]] table) holds a list of conditions:

    {"name": "C3", "controller": "foac", "schedule": "subtask", "m": 50,
     "b": {"idle": 300, "driving": 200, "contact": 400},
     "alpha": {"idle": 1.0, "driving": 1.0, "contact": 0.85},
     "t_w_s": 0.2, "ramp": "linear"}

Schedules:
- ``fixed``: m, b, alpha are numbers (C1, T1).
- ``subtask``: each of m, b, alpha is a number or an {idle, driving, contact} table; a change of
  the processed subtask ramps the parameters to the new values over ``t_w_s`` (C2, C3).
- ``distance``: each is a number or a [at start, at contact] pair, interpolated linearly with
  the drill's progress from its start position to the workpiece surface (T2, T3).

    phrilab conditions --list
    phrilab conditions --check my-conditions.json
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any, Final

from controller.errors import InputError
from controller.subtask import NAMES

CONTROLLERS: Final = ("ioac", "foac")
SCHEDULES: Final = ("fixed", "subtask", "distance")
RAMPS: Final = ("linear", "parabolic", "minimum-jerk")
PARAMETERS: Final = ("m", "b", "alpha")
DEFAULT_T_W_S: Final = 0.2
DEFAULT_RAMP: Final = "linear"
PARAMETER_MIN: Final = 0.0
"""m, b and alpha are all > PARAMETER_MIN (exclusive); with ALPHA_MAX, the one definition of a
valid parameter (parse time here, and the loop's per-cycle guard on the ramp output)."""
ALPHA_MAX: Final = 1.0
"""alpha <= ALPHA_MAX (inclusive): 1 is the integer-order controller."""
_FIELDS: Final = {"name", "description", "controller", "schedule", "t_w_s", "ramp", *PARAMETERS}
_UNITS: Final = {"m": "kg s^(alpha-1)", "b": "N s/m", "alpha": ""}
_SLOTS: Final = (
    "name",
    "controller",
    "schedule",
    "m",
    "b",
    "alpha",
    "t_w_s",
    "ramp",
    "description",
)


class Condition:
    """One admittance condition, validated (build it with `parse_condition`; immutable).

    Parameter tables are (idle, driving, contact) for ``subtask`` and ``fixed`` schedules (all
    three equal for ``fixed``), (start, contact) for ``distance``; m in kg s^(alpha-1), b in
    N s/m; t_w_s the ramp time, s. `to_dict()` is its one serialisation, `parse_condition` its
    one parse: ``parse_condition(c.to_dict()) == c``. (A plain class rather than a dataclass:
    the wire's decoder then hands a condition field to `parse_condition`.)
    """

    __slots__ = _SLOTS
    name: str
    controller: str
    schedule: str
    m: tuple[float, ...]
    b: tuple[float, ...]
    alpha: tuple[float, ...]
    t_w_s: float
    ramp: str
    description: str

    def __init__(
        self,
        *,
        name: str,
        controller: str,
        schedule: str,
        m: tuple[float, ...],
        b: tuple[float, ...],
        alpha: tuple[float, ...],
        t_w_s: float = DEFAULT_T_W_S,
        ramp: str = DEFAULT_RAMP,
        description: str = "",
    ) -> None:
        values = (name, controller, schedule, m, b, alpha, t_w_s, ramp, description)
        for slot, value in zip(_SLOTS, values, strict=True):
            object.__setattr__(self, slot, value)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"a Condition is immutable (cannot set {name})")

    def _key(self) -> tuple[object, ...]:
        return tuple(getattr(self, s) for s in _SLOTS)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Condition) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return "Condition(" + ", ".join(f"{s}={getattr(self, s)!r}" for s in _SLOTS) + ")"

    def values(self, parameter: str) -> tuple[float, ...]:
        return {"m": self.m, "b": self.b, "alpha": self.alpha}[parameter]

    @property
    def initial(self) -> tuple[float, float, float]:
        """(m, b, alpha) at the start of a trial (Idle, or the start of a distance schedule)."""
        return (self.m[0], self.b[0], self.alpha[0])

    @property
    def in_contact(self) -> tuple[float, float, float]:
        """(m, b, alpha) while drilling (Contact, or a distance schedule at the surface): the
        setting the Contact-phase stability map places the condition at."""
        return (self.m[-1], self.b[-1], self.alpha[-1])

    def to_dict(self) -> dict[str, Any]:
        """The canonical snapshot (what a protocol, a trial log and the status store): every
        parameter spelled out as its schedule's table, and every field that `parse_condition`
        would not restore by default (a fixed schedule at the default ramp omits t_w_s and
        ramp, which it does not use)."""
        out: dict[str, Any] = {
            "name": self.name,
            "controller": self.controller,
            "schedule": self.schedule,
        }
        for p in PARAMETERS:
            vals = self.values(p)
            if self.schedule == "fixed":
                out[p] = vals[0]
            elif self.schedule == "subtask":
                out[p] = dict(zip(NAMES, vals, strict=True))
            else:
                out[p] = list(vals)
        if self.schedule != "fixed" or (self.t_w_s, self.ramp) != (DEFAULT_T_W_S, DEFAULT_RAMP):
            out["t_w_s"] = self.t_w_s
            out["ramp"] = self.ramp
        if self.description:
            out["description"] = self.description
        return out


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"{where}: must be finite, got {value!r}")
    return x


def check_parameter(where: str, parameter: str, x: float, controller: str) -> None:
    """InputError unless `x` is a valid value of `parameter` ("m", "b", "alpha") for the
    controller: m, b > 0; 0 < alpha <= 1, and alpha = 1 for an ioac condition."""
    if parameter in ("m", "b") and not x > PARAMETER_MIN:
        raise InputError(f"{where}: {parameter} must be > 0 {_UNITS[parameter]}, got {x:g}")
    if parameter == "alpha":
        if not PARAMETER_MIN < x <= ALPHA_MAX:
            raise InputError(f"{where}: alpha must be in (0, 1], got {x:g}")
        if controller == "ioac" and x != ALPHA_MAX:
            raise InputError(f"{where}: an ioac condition needs alpha = 1, got {x:g} (use foac)")


def _table(where: str, parameter: str, raw: Any, schedule: str, controller: str) -> tuple:
    if schedule == "fixed" or isinstance(raw, int | float) and not isinstance(raw, bool):
        x = _number(where, raw)
        check_parameter(where, parameter, x, controller)
        return (x,) * (3 if schedule != "distance" else 2)
    if schedule == "subtask":
        if not isinstance(raw, Mapping):
            raise InputError(f"{where}: expected a number or an {{idle, driving, contact}} table")
        unknown = set(raw) - set(NAMES)
        missing = [n for n in NAMES if n not in raw]
        if unknown:
            raise InputError(f"{where}: unknown subtask {sorted(unknown)[0]!r}")
        if missing:
            raise InputError(f"{where}: missing subtask {missing[0]!r}")
        keys = [f"{where}.{n}" for n in NAMES]
        vals = tuple(_number(k, raw[n]) for k, n in zip(keys, NAMES, strict=True))
    else:
        if not isinstance(raw, Sequence) or isinstance(raw, str) or len(raw) != 2:
            raise InputError(f"{where}: expected a number or a [start, contact] pair")
        keys = [f"{where}[{i}]" for i in range(2)]
        vals = tuple(_number(k, v) for k, v in zip(keys, raw, strict=True))
    for k, x in zip(keys, vals, strict=True):
        check_parameter(k, parameter, x, controller)
    return vals


def parse_condition(raw: Any, where: str = "condition") -> Condition:
    """Validate one condition mapping; InputError names the first bad field."""
    if not isinstance(raw, Mapping):
        raise InputError(f"{where}: expected a table of fields, got {type(raw).__name__}")
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{where}.name: required, a non-empty string")
    where = f"condition {name!r}"
    unknown = sorted(set(raw) - _FIELDS)
    if unknown:
        raise InputError(f"{where}: unknown field {unknown[0]!r}")
    controller = raw.get("controller")
    if controller not in CONTROLLERS:
        raise InputError(f"{where}.controller: must be one of {', '.join(CONTROLLERS)}")
    schedule = raw.get("schedule", "fixed")
    if schedule not in SCHEDULES:
        raise InputError(f"{where}.schedule: must be one of {', '.join(SCHEDULES)}")
    tables = {}
    for p in PARAMETERS:
        if p not in raw:
            if p == "alpha":
                tables[p] = (1.0,) * (2 if schedule == "distance" else 3)
                continue
            raise InputError(f"{where}.{p}: required")
        tables[p] = _table(f"{where}.{p}", p, raw[p], schedule, controller)
    t_w = _number(f"{where}.t_w_s", raw.get("t_w_s", DEFAULT_T_W_S))
    if t_w < 0:
        raise InputError(f"{where}.t_w_s: must be >= 0 s, got {t_w:g}")
    ramp = raw.get("ramp", DEFAULT_RAMP)
    if ramp not in RAMPS:
        raise InputError(f"{where}.ramp: must be one of {', '.join(RAMPS)}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{where}.description: must be a string")
    return Condition(
        name=name.strip(),
        controller=controller,
        schedule=schedule,
        m=tables["m"],
        b=tables["b"],
        alpha=tables["alpha"],
        t_w_s=t_w,
        ramp=ramp,
        description=description,
    )


def parse_conditions(raw: Any, where: str = "conditions") -> dict[str, Condition]:
    """A list of conditions (or {"conditions": [...]}) -> {name: Condition}, names unique."""
    if isinstance(raw, Mapping) and "conditions" in raw:
        raw = raw["conditions"]
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{where}: expected a non-empty list of conditions")
    out: dict[str, Condition] = {}
    for i, item in enumerate(raw):
        cond = parse_condition(item, where=f"{where}[{i}]")
        if cond.name in out:
            raise InputError(f"{where}: duplicate condition name {cond.name!r}")
        out[cond.name] = cond
    return out


def load_conditions(path: str | Path) -> dict[str, Condition]:
    """Read a JSON or TOML condition file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read condition file {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not UTF-8 text") from None
    try:
        raw = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{p}: not valid {p.suffix.lstrip('.') or 'JSON'}: {exc}") from None
    return parse_conditions(raw, where=p.name)


def library() -> dict[str, Condition]:
    """The shipped condition library: C1-C3 (testing study) and T1-T3 (training study)."""
    text = resources.files("controller").joinpath("data/conditions.json").read_text("utf-8")
    return parse_conditions(json.loads(text), where="condition library")


def resolve(names: Iterable[str], extra: Mapping[str, Condition] | None = None) -> list[Condition]:
    """Conditions by name from the library (and extra ones); InputError for an unknown name."""
    known = {**library(), **(extra or {})}
    out = []
    for n in names:
        if n not in known:
            raise InputError(f"unknown condition {n!r} (known: {', '.join(sorted(known))})")
        out.append(known[n])
    return out
