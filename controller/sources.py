"""Subtask sources: what the loop asks each cycle for class probabilities and a raw label.

- `oracle`: the simulation's ground truth (experiments and tests);
- `rules`: the rule baseline (RuleParams), tuned on the simulated training study;
- the MLP classifier (`controller.mlp.MlpSource`).

Every source is batched (rows = trials) and fills `probs` (B, 3), `raw` (B,) and `valid` (B,)
in `update`. A row whose output is not valid makes the loop fall back to the condition's most
stable (Contact) parameters.
"""

from __future__ import annotations

import functools
import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE, N_CLASSES
from controller.xp import Bits, Value

FEATURES = ("v_mps", "f_int_n", "f_h_n")
"""Classifier input features, in window order (paper: v, F_int, F_h)."""

FEATURE_NAMES: dict[str, str] = {"v": "v_mps", "f_int": "f_int_n", "f_h": "f_h_n"}
"""Short names (`phrilab train --features v,f_int`) of the FEATURES."""


def parse_features(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """'v,f_int' (short or full names) -> the subset of FEATURES, in FEATURES order; an
    InputError names a bad entry."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    chosen = set()
    for part in (p.strip() for p in parts):
        if not part:
            continue
        name = FEATURE_NAMES.get(part, part)
        if name not in FEATURES:
            known = ", ".join([*FEATURE_NAMES, *FEATURES])
            raise InputError(f"features: unknown feature {part!r} (one of {known})")
        chosen.add(name)
    if not chosen:
        raise InputError("features: give at least one of v, f_int, f_h")
    return tuple(f for f in FEATURES if f in chosen)


@dataclass(slots=True)
class Observation:
    """One cycle's measurements, each of shape (B,) — or Python scalars for the one row of a
    scalar-mode loop (controller.xp)."""

    t_s: Value
    x_m: Value
    v_mps: Value
    f_int_n: Value
    f_h_n: Value
    truth: Bits  # int8 subtask codes, -1 unknown


class SignalWindow:
    """The last `length` samples of the features (default (v, F_int, F_h)) per row, oldest
    first.

    `view()` is a (B, length, n_features) view without copying (double-length ring); each
    row's (length, n_features) block is contiguous (the whole view when B = 1).
    """

    def __init__(self, batch: int, length: int = 60, features: tuple[str, ...] = FEATURES) -> None:
        self.length = int(length)
        self.features = tuple(features)
        self._buf = np.zeros((batch, 2 * self.length, len(self.features)))
        self._pos = self.length - 1
        self.count = np.zeros(batch, dtype=np.int64)  # samples seen since reset

    def push(self, obs: Observation) -> None:
        n = self.length
        p = (self._pos + 1) % n
        for i, name in enumerate(self.features):
            col = getattr(obs, name)
            self._buf[:, p, i] = col
            self._buf[:, p + n, i] = col
        self._pos = p
        self.count += 1

    def view(self) -> np.ndarray:
        p = self._pos
        return self._buf[:, p + 1 : p + 1 + self.length]

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        self._buf[rows] = 0.0
        self.count[rows] = 0

    @property
    def full(self) -> np.ndarray:
        return self.count >= self.length


class SubtaskSource(ABC):
    """Class probabilities (Idle, Driving, Contact) and a raw label per row, every cycle."""

    name: str = "source"

    def __init__(self, batch: int) -> None:
        self.probs = np.zeros((batch, N_CLASSES), dtype=np.float32)
        self.probs[:, IDLE] = 1.0
        self.raw = np.full(batch, IDLE, dtype=np.int8)
        self.valid = np.ones(batch, dtype=bool)

    @abstractmethod
    def update(self, obs: Observation) -> None:
        """Fill probs, raw and valid for this cycle."""

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:  # noqa: B027 (optional hook)
        """A new trial starts in these rows (sources with memory clear it)."""

    def warm(self) -> None:  # noqa: B027 (optional hook)
        """A dry run of `update`'s heavy part on data already held, changing no output
        (controller.timer: cache warming before the cycle's input arrives)."""

    def describe(self) -> dict[str, object]:
        """What the status block and trial metadata say about this source."""
        return {"source": self.name}


_ONE_HOT = np.vstack([np.eye(N_CLASSES, dtype=np.float32), np.zeros((1, N_CLASSES), np.float32)])


class OracleSource(SubtaskSource):
    """Ground truth from the simulation: one-hot probabilities; invalid where truth is unknown."""

    name = "oracle"

    def update(self, obs: Observation) -> None:
        truth = obs.truth
        self.valid[:] = truth >= 0
        self.raw[:] = truth  # -1 (unknown) stays -1
        self.probs[:] = _ONE_HOT[truth]  # row -1 of the table is all zeros


@dataclass(frozen=True)
class RuleParams:
    """Parameters of the rule baseline (the audit's rule shape, issue 12), in N, s and m/s.

    All cues are trailing means over the last samples of the trial (fewer at its start):

    - Contact: the short mean of F_h - F_int (the workpiece's force: human and interaction
      forces part ways, the paper's own Contact cue) over `contact_window_s` rises above
      `contact_on_n`; it stays Contact until the mean falls below `contact_off_n`
      (hysteresis; equal thresholds: none).
    - Driving (when not Contact): the mean |F_h| over `grip_window_s` above `grip_on_n` (held
      until below `grip_off_n`), or the standard deviation of F_h over `spread_window_s`
      above `spread_n` (None: cue off), or the mean |v| over `grip_window_s` above
      `moving_mps` (None: off).
    - Idle otherwise.

    The shipped values (`tuned_rule_params`, controller/data/rules.json) are tuned on the
    simulated training study only (benchmarks/tune_rules.py, docs/classifier.md).
    """

    contact_window_s: float = 0.03
    contact_on_n: float = 2.0
    contact_off_n: float = 2.0
    grip_window_s: float = 0.03
    grip_on_n: float = 0.6
    grip_off_n: float = 0.6
    spread_window_s: float = 0.12
    spread_n: float | None = 0.1
    moving_mps: float | None = None

    def __post_init__(self) -> None:
        for name in (
            "contact_window_s",
            "contact_on_n",
            "contact_off_n",
            "grip_window_s",
            "grip_on_n",
            "grip_off_n",
            "spread_window_s",
            "spread_n",
            "moving_mps",
        ):
            value = getattr(self, name)
            if value is None and name in ("spread_n", "moving_mps"):
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputError(f"rules parameter {name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"rules parameter {name} must be > 0, got {value!r}")
        if self.contact_off_n > self.contact_on_n or self.grip_off_n > self.grip_on_n:
            raise InputError("rules: an off threshold must not exceed its on threshold")

    def windows(self, rate_hz: float) -> tuple[int, int, int]:
        """(contact, grip, spread) window lengths in samples at this rate (at least 1)."""
        return (
            max(1, round(self.contact_window_s * rate_hz)),
            max(1, round(self.grip_window_s * rate_hz)),
            max(1, round(self.spread_window_s * rate_hz)),
        )

    def to_dict(self) -> dict[str, float | None]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, raw: object, where: str = "rules") -> RuleParams:
        if not isinstance(raw, dict):
            raise InputError(f"{where}: expected a table of rule parameters")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise InputError(f"{where}: unknown rule parameter {unknown[0]!r}")
        return cls(**raw)


RULES_FILE = "data/rules.json"
"""The tuned rule parameters, in the controller package (written by benchmarks/tune_rules.py)."""


def rule_params_from_text(text: str, where: str) -> RuleParams:
    """The "params" of a rules file's JSON text (format phrilab-rules); errors name `where`."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not valid JSON: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != "phrilab-rules":
        raise InputError(f'{where}: expected an object with "format": "phrilab-rules"')
    return RuleParams.from_dict(raw.get("params"), where)


def load_rule_params(path: str | Path) -> RuleParams:
    """The rule parameters of a rules file (as controller/data/rules.json)."""
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read the rules file: {exc.strerror}") from None
    return rule_params_from_text(text, str(p))


@functools.cache
def tuned_rule_params() -> RuleParams:
    """The shipped, tuned rule parameters (controller/data/rules.json, "params")."""
    text = resources.files("controller").joinpath(RULES_FILE).read_text("utf-8")
    return rule_params_from_text(text, f"controller/{RULES_FILE}")


class _Trailing:
    """Trailing sums of the last `n` values of one signal per row (a ring and a running
    sum; the same IEEE operations in the batched and the one-row path)."""

    def __init__(self, batch: int, n: int, scalar: bool) -> None:
        self.n = n
        self.scalar = scalar
        self.ring: Any = [0.0] * n if scalar else np.zeros((n, batch))
        self.sum: Any = 0.0 if scalar else np.zeros(batch)

    def push(self, k: int, x: Any) -> None:
        """Replace the value of slot k (the oldest) by x."""
        i = k % self.n
        if self.scalar:
            self.sum = self.sum + x - self.ring[i]
            self.ring[i] = x
        else:
            self.sum += x
            self.sum -= self.ring[i]
            self.ring[i] = x

    def reset(self, rows: np.ndarray | slice) -> None:
        if self.scalar:
            self.ring = [0.0] * self.n
            self.sum = 0.0
        else:
            self.ring[:, rows] = 0.0
            self.sum[rows] = 0.0


class RulesSource(SubtaskSource):
    """The rule baseline (RuleParams: the cues and their hysteresis), every cycle.

    B = 1 with Python-float observations (the real-time loop) runs on Python floats (a few
    microseconds per cycle); a batch runs the same arithmetic on numpy rows. A non-finite
    sample enters the cues as 0 and makes the row invalid until it has left every window.
    """

    name = "rules"

    def __init__(self, batch: int, rate_hz: float, params: RuleParams | None = None) -> None:
        super().__init__(batch)
        self.params = params if params is not None else tuned_rule_params()
        p = self.params
        self._nc, self._ng, self._ns = p.windows(rate_hz)
        self._longest = max(self._nc, self._ng, self._ns)
        self._scalar = batch == 1
        sc = self._scalar
        self._sep = _Trailing(batch, self._nc, sc)
        self._grip = _Trailing(batch, self._ng, sc)
        self._speed = _Trailing(batch, self._ng, sc)
        self._f = _Trailing(batch, self._ns, sc)
        self._f2 = _Trailing(batch, self._ns, sc)
        self._k = 0  # cycles pushed (the rings' slot; rows share it)
        self._count: Any = 0 if sc else np.zeros(batch, dtype=np.int64)  # since each row's reset
        self._bad: Any = 0 if sc else np.zeros(batch, dtype=np.int64)  # cycles until clean
        self._contact: Any = False if sc else np.zeros(batch, dtype=bool)
        self._grip_on: Any = False if sc else np.zeros(batch, dtype=bool)

    def update(self, obs: Observation) -> None:
        if self._scalar:
            self._update_one(obs)
        else:
            self._update_batch(obs)
        self._k += 1

    def _update_one(self, obs: Observation) -> None:
        p = self.params
        v, fi, fh = _one(obs.v_mps), _one(obs.f_int_n), _one(obs.f_h_n)
        if not (math.isfinite(v) and math.isfinite(fi) and math.isfinite(fh)):
            self._bad = self._longest
            v = fi = fh = 0.0
        k = self._k
        self._sep.push(k, fh - fi)
        self._grip.push(k, abs(fh))
        self._speed.push(k, abs(v))
        self._f.push(k, fh)
        self._f2.push(k, fh * fh)
        count = self._count = self._count + 1
        sep = self._sep.sum / min(count, self._nc)
        contact = (sep > p.contact_on_n) | (self._contact & (sep >= p.contact_off_n))
        ng = min(count, self._ng)
        grip = self._grip.sum / ng
        grip_on = (grip > p.grip_on_n) | (self._grip_on & (grip >= p.grip_off_n))
        driving = grip_on
        if p.moving_mps is not None:
            driving = driving | (self._speed.sum / ng > p.moving_mps)
        if p.spread_n is not None:
            ns = min(count, self._ns)
            mean = self._f.sum / ns
            var = self._f2.sum / ns - mean * mean
            driving = driving | (var > p.spread_n * p.spread_n)
        self._contact, self._grip_on = contact, grip_on
        code = CONTACT if contact else (DRIVING if driving else IDLE)
        self.raw[0] = code
        self.probs[0] = _ONE_HOT[code]
        bad = self._bad
        self.valid[0] = bad == 0
        if bad:
            self._bad = bad - 1

    def _update_batch(self, obs: Observation) -> None:
        p = self.params
        v = np.asarray(obs.v_mps, dtype=float)
        fi = np.asarray(obs.f_int_n, dtype=float)
        fh = np.asarray(obs.f_h_n, dtype=float)
        fresh = ~(np.isfinite(v) & np.isfinite(fi) & np.isfinite(fh))
        if fresh.any():
            self._bad[fresh] = self._longest
            v, fi, fh = (np.where(fresh, 0.0, x) for x in (v, fi, fh))
        k = self._k
        self._sep.push(k, fh - fi)
        self._grip.push(k, np.abs(fh))
        self._speed.push(k, np.abs(v))
        self._f.push(k, fh)
        self._f2.push(k, fh * fh)
        self._count += 1
        count = self._count
        sep = self._sep.sum / np.minimum(count, self._nc)
        contact = (sep > p.contact_on_n) | (self._contact & (sep >= p.contact_off_n))
        ng = np.minimum(count, self._ng)
        grip = self._grip.sum / ng
        grip_on = (grip > p.grip_on_n) | (self._grip_on & (grip >= p.grip_off_n))
        driving = grip_on.copy()
        if p.moving_mps is not None:
            driving |= self._speed.sum / ng > p.moving_mps
        if p.spread_n is not None:
            ns = np.minimum(count, self._ns)
            mean = self._f.sum / ns
            driving |= self._f2.sum / ns - mean * mean > p.spread_n * p.spread_n
        self._contact, self._grip_on = contact, grip_on
        self.raw[:] = np.where(contact, CONTACT, np.where(driving, DRIVING, IDLE))
        self.probs[:] = _ONE_HOT[self.raw]
        self.valid[:] = self._bad == 0
        np.subtract(self._bad, 1, out=self._bad, where=self._bad > 0)

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        for cue in (self._sep, self._grip, self._speed, self._f, self._f2):
            cue.reset(rows)
        if self._scalar:
            self._count, self._bad, self._contact, self._grip_on = 0, 0, False, False
        else:
            self._count[rows] = 0
            self._bad[rows] = 0
            self._contact[rows] = False
            self._grip_on[rows] = False
        self.raw[rows] = IDLE
        self.probs[rows] = _ONE_HOT[IDLE]
        self.valid[rows] = True

    def describe(self) -> dict[str, object]:
        return {"source": self.name, **self.params.to_dict()}


def _one(value: Any) -> float:
    """The one row's value: a scalar-mode loop passes floats, a batch of one arrays."""
    return value if isinstance(value, float) else float(value[0])
