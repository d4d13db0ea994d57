"""Automatic subtask onsets for recordings without ground truth (suggested `auto` labels).

The paper's labelling rule (Sec. 2.5), made robust and reproducible:

- Driving starts the first time the human force F_h leaves its resting level: the envelope
  |F_h - rest| (centred moving average over `envelope_s`) stays above `driving_high_n` for
  `sustain_s`; the onset is the last sample before that where the envelope was still below
  `driving_low_n` (the force had not yet risen above a resting hand's). `rest` is the median of
  F_h over the first `rest_s` of the recording (a trial starts Idle, with the hand off the
  handle); a sensor
  noisier than that raises the thresholds (low >= 1.2 x the resting envelope's peak, high >=
  2 x low).
- Contact starts when the human and interaction forces part ways: the separation
  F_h - F_int (the workpiece's reaction plus the drill's inertia; centred moving average over
  `separation_s`, one period of a 33 Hz drill vibration) stays above `contact_high_n` (above its
  resting level) for `sustain_s`, together with a deceleration (mean velocity over the
  `decel_s` after the onset below the mean over the `decel_s` before it); the onset is the last
  sample before the crossing where the separation was below `contact_low_n`.

Pure functions of arrays (numpy only); thresholds in `OnsetConfig`, tuned on simulated
training trials and checked on the testing ones (docs/classifier.md quotes the errors).

    from analysis.labels import suggest_onsets
    suggest_onsets(trial.records)   # {"driving": t_s or None, "contact": t_s or None}
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE, UNKNOWN


@dataclass(frozen=True)
class OnsetConfig:
    """Thresholds (N), durations (s) of the onset detectors."""

    rest_s: float = 0.3
    envelope_s: float = 0.04
    driving_high_n: float = 2.5  # above a resting hand's force and tremor (docs/simulation.md)
    driving_low_n: float = 2.0  # the simulation's truth threshold for intentional force
    separation_s: float = 0.03
    contact_high_n: float = 2.5
    contact_low_n: float = 0.8
    sustain_s: float = 0.05
    decel_s: float = 0.1
    require_deceleration: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "require_deceleration":
                continue
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"onset setting {f.name} must be > 0, got {value!r}")
        if self.driving_low_n >= self.driving_high_n or self.contact_low_n >= self.contact_high_n:
            raise InputError("onset low thresholds must be below the high ones")


def _samples(seconds: float, rate_hz: float) -> int:
    return max(1, int(round(seconds * rate_hz)))


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples (zero phase); the ends average what exists."""
    x = np.asarray(x, dtype=float)
    if n <= 1 or x.size == 0:
        return x.copy()
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(x.size)
    lo = np.clip(i - n // 2, 0, x.size)
    hi = np.clip(i - n // 2 + n, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def _sustained(above: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices k >= start where above[k : k + n] are all True."""
    if above.size < n:
        return np.zeros(0, dtype=np.int64)
    run = np.lib.stride_tricks.sliding_window_view(above, n).all(axis=1)
    hits = np.flatnonzero(run)
    return hits[hits >= start]


def _backtrack(signal: np.ndarray, k: int, low: float, floor: int) -> int:
    """The first sample after the last one at or before k whose signal was <= low."""
    below = np.flatnonzero(signal[floor : k + 1] <= low)
    return floor + int(below[-1]) + 1 if below.size else floor


def rate_from_times(t_s: np.ndarray) -> float:
    """Sample rate from timestamps (median step), Hz; InputError if there is none."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        raise InputError("a recording needs at least two samples to have a rate")
    dt = float(np.median(np.diff(t)))
    if not (np.isfinite(dt) and dt > 0):
        raise InputError("timestamps do not increase: no sample rate")
    return 1.0 / dt


def onset_indices(
    t_s: np.ndarray,
    v_mps: np.ndarray,
    f_int_n: np.ndarray,
    f_h_n: np.ndarray,
    config: OnsetConfig | None = None,
) -> tuple[int | None, int | None]:
    """Sample indices of the Driving and Contact onsets (None where not found).

    All arrays (n,). Contact is searched only after Driving.
    """
    cfg = config or OnsetConfig()
    arrays = [np.asarray(a, dtype=float) for a in (t_s, v_mps, f_int_n, f_h_n)]
    n = arrays[0].size
    if any(a.shape != (n,) for a in arrays):
        raise InputError("onset detection needs 1-D arrays of equal length")
    t, v, f_int, f_h = arrays
    bad = ~np.isfinite(np.stack(arrays)).all(axis=0)
    if bad.any():
        raise InputError(f"non-finite sample at index {int(np.flatnonzero(bad)[0])}")
    rate = rate_from_times(t)
    rest_n = _samples(cfg.rest_s, rate)
    sustain = _samples(cfg.sustain_s, rate)
    if n < rest_n + sustain:
        return None, None
    rest = float(np.median(f_h[:rest_n]))
    env = moving_average(np.abs(f_h - rest), _samples(cfg.envelope_s, rate))
    # A noisier sensor than the simulated one raises both thresholds above its own floor.
    low = max(cfg.driving_low_n, 1.2 * float(env[:rest_n].max()))
    high = max(cfg.driving_high_n, 2.0 * low)
    hits = _sustained(env > high, sustain, start=rest_n)
    if hits.size == 0:
        return None, None
    driving = _backtrack(env, int(hits[0]), low, floor=0)

    sep = f_h - f_int
    sep = moving_average(sep - float(np.median(sep[:rest_n])), _samples(cfg.separation_s, rate))
    decel = _samples(cfg.decel_s, rate)
    above = sep > cfg.contact_high_n
    contact = None
    for k in _sustained(above, sustain, start=driving):
        if k > 0 and above[k - 1]:
            continue  # not the start of a run
        onset = _backtrack(sep, int(k), cfg.contact_low_n, floor=driving)
        before = v[max(driving, onset - decel) : onset]
        after = v[onset : onset + decel]
        slows = before.size > 0 and after.size > 0 and after.mean() < before.mean()
        if slows or not cfg.require_deceleration:
            contact = onset
            break
    return driving, contact


def suggest_onsets(
    records: np.ndarray, config: OnsetConfig | None = None
) -> dict[str, float | None]:
    """Suggested onsets of a trial's records (controller.wire.RECORD_DTYPE), on the records'
    clock: {"driving": t_s or None, "contact": t_s or None}."""
    d, c = onset_indices(
        records["t_s"], records["v_mps"], records["f_int_n"], records["f_h_n"], config
    )
    t = records["t_s"]
    return {
        "driving": None if d is None else float(t[d]),
        "contact": None if c is None else float(t[c]),
    }


def labels_from_onsets(
    t_s: np.ndarray, driving_s: float | None, contact_s: float | None
) -> np.ndarray:
    """Per-sample subtask codes (n,) int8 from onsets: Idle before Driving, Driving before
    Contact, Contact after. A trial without a Driving onset is unlabelled (all -1); a Contact
    onset without a Driving one, or before it, is refused."""
    t = np.asarray(t_s, dtype=float)
    out = np.full(t.size, UNKNOWN, dtype=np.int8)
    if driving_s is None:
        if contact_s is not None:
            raise InputError("a Contact onset needs a Driving onset before it")
        return out
    if contact_s is not None and contact_s < driving_s:
        raise InputError(f"Contact onset {contact_s} s is before the Driving onset {driving_s} s")
    out[:] = IDLE
    out[t >= driving_s] = DRIVING
    if contact_s is not None:
        out[t >= contact_s] = CONTACT
    return out


def _error_stats(errors: list[float | None]) -> dict[str, float | int | None]:
    found = np.array([e for e in errors if e is not None], dtype=float)
    if found.size == 0:
        return {"n": 0, "missed": len(errors), "median": None, "abs_p90": None, "abs_max": None}
    return {
        "n": int(found.size),
        "missed": int(len(errors) - found.size),
        "median": float(np.median(found)),
        "abs_p90": float(np.percentile(np.abs(found), 90)),
        "abs_max": float(np.abs(found).max()),
    }


def onset_report(
    trials: list[tuple[str, np.ndarray]], config: OnsetConfig | None = None
) -> dict[str, object]:
    """Suggestions for (key, records) pairs and, where records carry ground truth, the onset
    errors (suggested - true, ms): {"trials": [{key, driving, contact, error_ms}],
    "errors_ms": {"driving": stats, "contact": stats}} (stats: n, missed, median, abs_p90,
    abs_max; a trial with truth but no suggestion counts as missed)."""
    rows: list[dict[str, object]] = []
    errors: dict[str, list[float | None]] = {"driving": [], "contact": []}
    for key, rec in trials:
        got = suggest_onsets(rec, config)
        truth = rec["truth"]
        err: dict[str, float | None] = {}
        for name, code in (("driving", DRIVING), ("contact", CONTACT)):
            hit = (
                np.flatnonzero(truth >= code) if code == DRIVING else np.flatnonzero(truth == code)
            )
            if not hit.size:
                continue
            value = got[name]
            err[name] = None if value is None else (value - float(rec["t_s"][hit[0]])) * 1000.0
            errors[name].append(err[name])
        rows.append({"key": key, **got, "error_ms": err})
    return {"trials": rows, "errors_ms": {k: _error_stats(v) for k, v in errors.items()}}
