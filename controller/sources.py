"""Subtask sources: what the loop asks each cycle for class probabilities and a raw label.

- `oracle`: the simulation's ground truth (experiments and tests);
- `rules`: a threshold baseline in the spirit of the paper's labeling rule;
- the MLP classifier (`controller.mlp.MlpSource`).

Every source is batched (rows = trials) and fills `probs` (B, 3), `raw` (B,) and `valid` (B,)
in `update`. A row whose output is not valid makes the loop fall back to the condition's most
stable (Contact) parameters.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE, N_CLASSES
from controller.xp import Bits, Value

FEATURES = ("v_mps", "f_int_n", "f_h_n")
"""Classifier input features, in window order (paper: v, F_int, F_h)."""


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
    """The last `length` samples of (v, F_int, F_h) per row, oldest first.

    `view()` is a (B, length, 3) view without copying (double-length ring); each row's
    (length, 3) block is contiguous (the whole view when B = 1).
    """

    def __init__(self, batch: int, length: int = 60) -> None:
        self.length = int(length)
        self._buf = np.zeros((batch, 2 * self.length, len(FEATURES)))
        self._pos = self.length - 1
        self.count = np.zeros(batch, dtype=np.int64)  # samples seen since reset

    def push(self, obs: Observation) -> None:
        n = self.length
        p = (self._pos + 1) % n
        for i, name in enumerate(FEATURES):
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
class RuleThresholds:
    """Thresholds of the rule baseline, on signals smoothed with time constant `smooth_s`.

    Contact: the human and interaction forces part ways, F_h - F_int > separation_n (the
    workpiece pushes back). Driving: a grip force |F_h| > grip_n or motion |v| > moving_mps.
    Idle otherwise. Defaults are tuned on the simulated training study (plywood, 2000 rpm).
    """

    grip_n: float = 2.0
    moving_mps: float = 0.01
    separation_n: float = 5.0
    smooth_s: float = 0.02

    def __post_init__(self) -> None:
        for field in ("grip_n", "moving_mps", "separation_n", "smooth_s"):
            value = getattr(self, field)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"rules threshold {field} must be > 0, got {value!r}")


class RulesSource(SubtaskSource):
    """Threshold baseline in the spirit of the paper's labeling rule (see RuleThresholds)."""

    name = "rules"

    def __init__(
        self, batch: int, rate_hz: float, thresholds: RuleThresholds | None = None
    ) -> None:
        super().__init__(batch)
        self.thresholds = thresholds or RuleThresholds()
        self._k = 1.0 - np.exp(-1.0 / (rate_hz * self.thresholds.smooth_s))
        self._v = np.zeros(batch)
        self._fh = np.zeros(batch)
        self._fint = np.zeros(batch)

    def update(self, obs: Observation) -> None:
        k, th = self._k, self.thresholds
        self._v += k * (obs.v_mps - self._v)
        self._fh += k * (obs.f_h_n - self._fh)
        self._fint += k * (obs.f_int_n - self._fint)
        contact = (self._fh - self._fint) > th.separation_n
        driving = (np.abs(self._fh) > th.grip_n) | (np.abs(self._v) > th.moving_mps)
        self.raw[:] = np.where(contact, CONTACT, np.where(driving, DRIVING, IDLE))
        self.probs[:] = 0.0
        self.probs[np.arange(self.raw.size), self.raw] = 1.0
        self.valid[:] = np.isfinite(self._fh) & np.isfinite(self._fint) & np.isfinite(self._v)

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        self._v[rows] = 0.0
        self._fh[rows] = 0.0
        self._fint[rows] = 0.0

    def describe(self) -> dict[str, object]:
        th = self.thresholds
        return {
            "source": self.name,
            "grip_n": th.grip_n,
            "moving_mps": th.moving_mps,
            "separation_n": th.separation_n,
            "smooth_s": th.smooth_s,
        }
