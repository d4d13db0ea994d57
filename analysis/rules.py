"""Tuning the rule baseline (controller.sources.RuleParams) on training-domain data only.

    python benchmarks/tune_rules.py --write          # the shipped controller/data/rules.json

    from analysis.rules import RuleGrid, tune_rules
    result = tune_rules(fit_trials, select_trials)   # participant-disjoint training trials
    result.chosen                                    # the RuleParams to ship

The procedure mirrors the MLP's selection (docs/classifier.md, "Model selection"):

1. Every rule of the grid (`RuleGrid`: Contact window, threshold and hysteresis x Driving
   grip window, threshold and hysteresis x force-spread window and threshold x a velocity
   cue) is scored by its raw sample accuracy on the fitting trials (the same participants the
   MLP is fitted on), computed for all of them at once: the Contact masks of every Contact
   rule against the Driving masks of every Driving rule, as count matrices.
2. The `top` rules by that score are run through the subtask processor (the loop's vote and
   hold) on the selection trials (held-out training participants, the MLP's selection set);
   the rule with the best processed accuracy there (then raw accuracy) is chosen.

The cues here are vectorised (cumulative sums) and agree with `RulesSource`, the loop's
implementation, to rounding (tests/test_rules.py checks the labels are the same).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from analysis.datasets import LabelledTrial
from analysis.evaluation import Evaluation, evaluate
from controller.errors import InputError
from controller.sources import RuleParams
from controller.subtask import CONTACT, DRIVING, IDLE


def trailing_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Mean of the last n samples at every sample (fewer at the start), as RulesSource."""
    c = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
    i = np.arange(1, x.size + 1)
    lo = np.maximum(i - n, 0)
    return (c[i] - c[lo]) / np.minimum(i, n)


def hysteresis(m: np.ndarray, on: float, off: float, starts: np.ndarray) -> np.ndarray:
    """State that turns on where m > on and off where m < off, False at every `starts`
    sample before its own test (RulesSource: state = m > on | (state & m >= off))."""
    idx = np.arange(m.size)
    last_on = np.maximum.accumulate(np.where(m > on, idx, -1))
    last_off = np.maximum.accumulate(np.where((m < off) | starts, idx, -1))
    return last_on >= last_off


class Cues:
    """The rule cues of several trials back to back (whole recordings), cached per window."""

    def __init__(self, trials: Sequence[LabelledTrial]) -> None:
        if not trials:
            raise InputError("no trials to tune the rules on")
        rates = sorted({t.rate_hz for t in trials})
        if len(rates) != 1:
            raise InputError(f"trials at different rates {rates}: tune one rate at a time")
        self.rate_hz = rates[0]
        self.trials = list(trials)
        self.lengths = np.array([len(t.records) for t in trials])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        n = int(self.offsets[-1])
        self.starts = np.zeros(n, dtype=bool)
        self.starts[self.offsets[:-1]] = True
        self.counted = np.zeros(n, dtype=bool)  # start to RETRACT, known truth
        self.truth = np.full(n, -1, dtype=np.int8)
        for t, a in zip(trials, self.offsets[:-1], strict=True):
            self.truth[a : a + len(t.records)] = t.labels
            self.counted[a : a + t.end] = t.labels[: t.end] >= 0
        self._sig = {
            "sep": [t.records["f_h_n"].astype(float) - t.records["f_int_n"] for t in trials],
            "grip": [np.abs(t.records["f_h_n"].astype(float)) for t in trials],
            "speed": [np.abs(t.records["v_mps"].astype(float)) for t in trials],
            "f": [t.records["f_h_n"].astype(float) for t in trials],
        }
        self._cache: dict[tuple[str, int], np.ndarray] = {}

    def samples(self, seconds: float) -> int:
        return max(1, round(seconds * self.rate_hz))

    def mean(self, cue: str, seconds: float) -> np.ndarray:
        n = self.samples(seconds)
        key = (cue, n)
        if key not in self._cache:
            self._cache[key] = np.concatenate([trailing_mean(x, n) for x in self._sig[cue]])
        return self._cache[key]

    def variance(self, seconds: float) -> np.ndarray:
        n = self.samples(seconds)
        key = ("var", n)
        if key not in self._cache:
            parts = []
            for f in self._sig["f"]:
                m = trailing_mean(f, n)
                parts.append(trailing_mean(f * f, n) - m * m)
            self._cache[key] = np.concatenate(parts)
        return self._cache[key]

    def contact(self, p: RuleParams) -> np.ndarray:
        m = self.mean("sep", p.contact_window_s)
        return hysteresis(m, p.contact_on_n, p.contact_off_n, self.starts)

    def grip(self, p: RuleParams) -> np.ndarray:
        m = self.mean("grip", p.grip_window_s)
        return hysteresis(m, p.grip_on_n, p.grip_off_n, self.starts)

    def driving(self, p: RuleParams, grip: np.ndarray | None = None) -> np.ndarray:
        out = (self.grip(p) if grip is None else grip).copy()
        if p.moving_mps is not None:
            out |= self.mean("speed", p.grip_window_s) > p.moving_mps
        if p.spread_n is not None:
            out |= self.variance(p.spread_window_s) > p.spread_n * p.spread_n
        return out

    def labels(self, p: RuleParams) -> list[np.ndarray]:
        """Raw labels per trial (whole recordings) of the rule `p`."""
        lab = np.where(self.contact(p), CONTACT, np.where(self.driving(p), DRIVING, IDLE))
        lab = lab.astype(np.int8)
        return [lab[a:b].copy() for a, b in itertools.pairwise(self.offsets)]


@dataclass(frozen=True)
class RuleGrid:
    """The rules compared (seconds, N, m/s). Ratios give the off threshold as a share of the
    on threshold (1: no hysteresis); None switches a Driving cue off."""

    contact_window_s: tuple[float, ...] = (0.004, 0.01, 0.02, 0.03, 0.05)
    contact_on_n: tuple[float, ...] = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
    contact_off_ratio: tuple[float, ...] = (1.0, 0.5)
    grip_window_s: tuple[float, ...] = (0.03, 0.06, 0.12, 0.25)
    grip_on_n: tuple[float, ...] = (0.6, 1.0, 1.5, 2.0, 2.5, 3.0)
    grip_off_ratio: tuple[float, ...] = (1.0, 0.6)
    spread: tuple[tuple[float, float] | None, ...] = (
        None,
        (0.12, 0.2),
        (0.12, 0.3),
        (0.12, 0.5),
        (0.24, 0.3),
        (0.24, 0.5),
    )
    moving_mps: tuple[float | None, ...] = (None, 0.0005, 0.001, 0.002, 0.005, 0.01)

    def contact_rules(self) -> list[dict[str, float]]:
        return [
            {"contact_window_s": w, "contact_on_n": on, "contact_off_n": on * r}
            for w, on, r in itertools.product(
                self.contact_window_s, self.contact_on_n, self.contact_off_ratio
            )
        ]

    def grip_rules(self) -> list[dict[str, float]]:
        return [
            {"grip_window_s": w, "grip_on_n": on, "grip_off_n": on * r}
            for w, on, r in itertools.product(
                self.grip_window_s, self.grip_on_n, self.grip_off_ratio
            )
        ]

    def extra_rules(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for spread, moving in itertools.product(self.spread, self.moving_mps):
            w, n = spread if spread is not None else (0.12, None)
            out.append({"spread_window_s": w, "spread_n": n, "moving_mps": moving})
        return out

    @property
    def size(self) -> int:
        return len(self.contact_rules()) * len(self.grip_rules()) * len(self.extra_rules())


@dataclass
class Candidate:
    params: RuleParams
    fit_raw_accuracy: float
    select: Evaluation | None = None

    def row(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "params": self.params.to_dict(),
            "fit_raw_accuracy": self.fit_raw_accuracy,
        }
        if self.select is not None:
            out.update(selection_figures(self.select))
        return out


def selection_figures(ev: Evaluation) -> dict[str, Any]:
    """The figures a selection table shows for one evaluated candidate."""
    events = ev.events
    return {
        "raw_accuracy": ev.raw["overall"].accuracy,
        "processed_accuracy": ev.processed["overall"].accuracy,
        "delay_ms_median": {k: s.median for k, s in ev.delays.items()},
        "misses": {k: s.misses for k, s in ev.delays.items()},
        "false_transitions_per_trial": None
        if events is None
        else events.false_transitions_per_trial,
        "early_detections": None if events is None else events.early_detections,
    }


@dataclass
class TuneResult:
    grid_size: int
    fit_trials: int
    select_trials: int
    candidates: list[Candidate]  # the top rules, best processed selection accuracy first
    references: dict[str, Candidate] = field(default_factory=dict)

    @property
    def chosen(self) -> RuleParams:
        return self.candidates[0].params

    def to_dict(self) -> dict[str, Any]:
        return {
            "grid_size": self.grid_size,
            "fit_trials": self.fit_trials,
            "select_trials": self.select_trials,
            "chosen": self.chosen.to_dict(),
            "candidates": [c.row() for c in self.candidates],
            "references": {k: c.row() for k, c in self.references.items()},
        }


def _grid_accuracy(cues: Cues, grid: RuleGrid, chunk: int = 64) -> list[tuple[float, RuleParams]]:
    """Raw accuracy over the counted samples of every rule of the grid."""
    counted = cues.counted
    truth = cues.truth[counted]
    n = truth.size
    t0, t1, t2 = (truth == IDLE), (truth == DRIVING), (truth == CONTACT)
    contact_rules = grid.contact_rules()
    c_masks = []
    for c in contact_rules:
        p = RuleParams(**c)
        c_masks.append(cues.contact(p)[counted])
    cm = np.array(c_masks)
    base = (cm & t2).sum(axis=1) + (~cm & t0).sum(axis=1)  # before any Driving cue
    free0 = (~cm & t0).astype(np.float32)  # not Contact, truly Idle
    free1 = (~cm & t1).astype(np.float32)
    del cm, c_masks
    drive_rules: list[dict[str, Any]] = []
    masks: list[np.ndarray] = []
    out: list[tuple[float, RuleParams]] = []

    def flush() -> None:
        if not masks:
            return
        d = np.array(masks, dtype=np.float32).T  # (n, k)
        gain = free1 @ d - free0 @ d  # Driving right minus Idle lost, per (contact, drive)
        acc = (base[:, None] + gain) / n
        for ci, c in enumerate(contact_rules):
            for di, dr in enumerate(drive_rules):
                out.append((float(acc[ci, di]), RuleParams(**c, **dr)))
        masks.clear()
        drive_rules.clear()

    for g in grid.grip_rules():
        grip = cues.grip(RuleParams(**g))
        for extra in grid.extra_rules():
            p = RuleParams(**g, **extra)
            drive_rules.append({**g, **extra})
            masks.append(cues.driving(p, grip)[counted])
            if len(masks) >= chunk:
                flush()
    flush()
    return out


def score_rule(cues: Cues, params: RuleParams, source: str = "rules") -> Evaluation:
    """The evaluation (raw, processed, delays, events) of a rule on these cues' trials."""
    raws = cues.labels(params)
    return evaluate(cues.trials, lambda _: raws, source=source)


def tune_rules(
    fit: Sequence[LabelledTrial],
    select: Sequence[LabelledTrial],
    grid: RuleGrid | None = None,
    *,
    top: int = 25,
    references: dict[str, RuleParams] | None = None,
    progress: Callable[[str], None] | None = None,
) -> TuneResult:
    """Grid on `fit` by raw accuracy, the best `top` re-scored on `select` (processed)."""
    grid = grid or RuleGrid()
    fit_cues = Cues(fit)
    if progress:
        progress(f"scoring {grid.size} rules on {len(fit)} fitting trials")
    scored = _grid_accuracy(fit_cues, grid)
    scored.sort(key=lambda s: -s[0])
    sel_cues = Cues(select)
    if progress:
        progress(f"re-scoring the best {top} on {len(select)} selection trials")
    cands = [Candidate(p, acc, score_rule(sel_cues, p)) for acc, p in scored[:top]]

    def key(c: Candidate) -> tuple[float, float]:
        assert c.select is not None
        return (-c.select.processed["overall"].accuracy, -c.select.raw["overall"].accuracy)

    cands.sort(key=key)
    refs = {}
    for name, p in (references or {}).items():
        acc = float(
            (
                np.concatenate(fit_cues.labels(p))[fit_cues.counted]
                == fit_cues.truth[fit_cues.counted]
            ).mean()
        )
        refs[name] = Candidate(p, acc, score_rule(sel_cues, p))
    return TuneResult(grid.size, len(fit), len(select), cands, refs)
