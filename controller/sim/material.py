"""Workpiece materials: contact stiffness and damping, and the cutting model.

The bit tip presses into the material elastically, F_env = k_e d + b_e v for a penetration d
beyond the cut front (unilateral: no pull), and the hole deepens while the thrust is above a
threshold: d(hole)/dt = kappa (F_env - f_threshold). Faster spindles cut faster
(kappa scales with rpm / reference_rpm). `push_factor` scales how hard people push on it.

A material file (JSON or TOML) holds the same fields as `Material`:

    {"name": "mdf", "k_e_npm": 15000, "b_e_nspm": 20, "f_threshold_n": 9,
     "kappa_mpns": 9e-5, "push_factor": 1.1}
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Final

from controller.errors import InputError

REFERENCE_RPM = 2000.0
DEFAULT_MATERIAL: Final = "plywood"
"""The workpiece of a station's simulated robot unless it names another (a key of PRESETS)."""


@dataclass(frozen=True)
class Material:
    name: str
    k_e_npm: float  # contact stiffness, N/m
    b_e_nspm: float  # contact damping, N s/m
    f_threshold_n: float  # thrust below which the bit does not cut, N
    kappa_mpns: float  # cutting rate per newton above threshold at REFERENCE_RPM, m/(N s)
    push_factor: float = 1.0  # participants' push force relative to plywood
    cut_noise: float = 0.06  # cutting-force fluctuation (chip load, plies), fraction of thrust

    def __post_init__(self) -> None:
        if not self.name:
            raise InputError("material: name is required")
        for f in fields(self):
            if f.name == "name":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputError(f"material {self.name!r}: {f.name} must be a number")
            if not math.isfinite(value) or value < 0:
                raise InputError(f"material {self.name!r}: {f.name} must be >= 0, got {value!r}")
        if self.k_e_npm <= 0 or self.kappa_mpns <= 0 or self.push_factor <= 0:
            raise InputError(
                f"material {self.name!r}: k_e_npm, kappa_mpns and push_factor must be > 0"
            )

    def cut_rate(self, rpm: float) -> float:
        """kappa at this spindle speed, m/(N s)."""
        return self.kappa_mpns * rpm / REFERENCE_RPM

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, Material] = {
    # 1 cm plywood (training study): stiff, needs a firm push to cut.
    "plywood": Material("plywood", 18000.0, 10.0, 10.0, 5.0e-5, 1.0, 0.06),
    # 1 cm cardboard (testing study): softer and lossier, cuts with less thrust. Its contact
    # stiffness puts the IOAC's Contact threshold (m = 50) at the paper's 250-300 N s/m.
    "cardboard": Material("cardboard", 12500.0, 20.0, 3.0, 3.5e-5, 0.6, 0.06),
}


def load_material(spec: str) -> Material:
    """A preset name or a path to a JSON/TOML material file."""
    if spec in PRESETS:
        return PRESETS[spec]
    path = Path(spec)
    if not path.suffix:
        raise InputError(
            f"unknown material {spec!r} (presets: {', '.join(PRESETS)}; or a .json/.toml file)"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read material file {path}: {exc.strerror or exc}") from None
    try:
        raw = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"material file {path}: not valid: {exc}") from None
    if not isinstance(raw, dict):
        raise InputError(f"material file {path}: expected a table of fields")
    known = {f.name for f in fields(Material)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise InputError(f"material file {path}: unknown field {unknown[0]!r}")
    required = [f.name for f in fields(Material) if f.name not in ("push_factor", "cut_noise")]
    for name in required:
        if name not in raw:
            raise InputError(f"material file {path}: missing field {name!r}")
    return Material(**raw)
