"""Evaluating a subtask classifier on recorded or simulated trials, as the paper reports it.

    phrilab evaluate --model model.phm --data studies/testing --json
    phrilab evaluate --source rules --data studies/testing

    from analysis.evaluation import evaluate, mlp_labeller
    result = evaluate(load_trials("studies/testing"), mlp_labeller(load_model("model.phm")))
    result.to_json()

Every trial is run offline exactly as the loop runs it: a raw label every cycle from the source
(the MLP on the window ending at that cycle, Idle until the window is full, computed in the
batch-invariant path, so the labels are bit-for-bit those of `MlpSource` in a simulated study),
then the subtask processor (`SubtaskProcessor.for_rate` with the loop's vote and hold). The
metrics compare with the true labels:

- accuracy, weighted F1 (per-class F1 weighted by the class's true count; F1 of a class never
  predicted is 0), the confusion matrix normalised by rows (rows = actual Idle, Driving,
  Contact, each divided by the class's true count; a row without samples is all 0); overall
  and per condition, for raw and processed labels. An invalid raw label (-1, non-finite input)
  counts as wrong and falls in no column (its row then sums to less than 1).
- detection delay per transition: the first sample whose processed label reaches Driving
  (Driving or Contact) / Contact, minus the true onset, in ms; median, mean, p90 over trials,
  and misses = trials whose transition was never detected. Negative: detected too early.

Which samples count: from the start to RETRACT (the first sample with phase TARGET), as the
paper labelled its recordings up to the target depth (`whole_trial` counts the retract too).
Detections are searched over the whole recording.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from analysis.datasets import LabelledTrial
from controller.errors import InputError
from controller.loop import LoopConfig
from controller.mlp import MlpModel
from controller.processor import SubtaskProcessor
from controller.sources import FEATURES, Observation, SubtaskSource
from controller.subtask import CONTACT, DRIVING, IDLE, N_CLASSES, NAMES

# ---------------------------------------------------------------------------------- metrics


def confusion_counts(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """(3, 3) int64: [actual, predicted] counts; predictions outside 0..2 are not counted."""
    t = np.asarray(y_true, dtype=np.int64)
    p = np.asarray(y_pred, dtype=np.int64)
    if t.shape != p.shape:
        raise InputError("true and predicted labels differ in length")
    ok = (t >= 0) & (t < N_CLASSES) & (p >= 0) & (p < N_CLASSES)
    return np.bincount(t[ok] * N_CLASSES + p[ok], minlength=N_CLASSES**2).reshape(
        N_CLASSES, N_CLASSES
    )


@dataclass(frozen=True)
class ClassMetrics:
    accuracy: float
    f1_weighted: float
    confusion: list[list[float]]  # row-normalised, rows = actual
    counts: list[list[int]]  # raw confusion counts
    n: int  # samples (with a known true label)

    def to_dict(self) -> dict[str, Any]:
        return {
            "accuracy": self.accuracy,
            "f1_weighted": self.f1_weighted,
            "confusion": self.confusion,
        }


def classification_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> ClassMetrics:
    """Accuracy, weighted F1 and row-normalised confusion; samples with y_true < 0 are left
    out."""
    t = np.asarray(y_true, dtype=np.int64)
    p = np.asarray(y_pred, dtype=np.int64)
    known = t >= 0
    t, p = t[known], p[known]
    n = int(t.size)
    cm = confusion_counts(t, p)
    support = np.bincount(t, minlength=N_CLASSES)[:N_CLASSES]
    predicted = cm.sum(axis=0)
    tp = np.diag(cm)
    f1 = np.zeros(N_CLASSES)
    denom = support + predicted  # 2 tp + fp + fn
    np.divide(2.0 * tp, denom, out=f1, where=denom > 0)
    rows = support[:, None].astype(float)  # all true samples, invalid predictions included
    norm = np.zeros(cm.shape)
    np.divide(cm, rows, out=norm, where=rows > 0)
    return ClassMetrics(
        accuracy=float((t == p).sum() / n) if n else 0.0,
        f1_weighted=float((f1 * support).sum() / n) if n else 0.0,
        confusion=[[float(v) for v in row] for row in norm],
        counts=[[int(v) for v in row] for row in cm],
        n=n,
    )


@dataclass(frozen=True)
class DelayStats:
    median: float | None
    mean: float | None
    p90: float | None
    misses: int
    n: int  # trials with this transition detected

    def to_dict(self) -> dict[str, Any]:
        return {"median": self.median, "mean": self.mean, "p90": self.p90, "misses": self.misses}


def delay_stats(delays_ms: Sequence[float | None]) -> DelayStats:
    """None entries are misses."""
    d = np.array([x for x in delays_ms if x is not None], dtype=float)
    misses = sum(x is None for x in delays_ms)
    if d.size == 0:
        return DelayStats(None, None, None, misses, 0)
    return DelayStats(
        float(np.median(d)), float(d.mean()), float(np.percentile(d, 90)), misses, int(d.size)
    )


def first_index(mask: np.ndarray) -> int | None:
    hit = np.flatnonzero(mask)
    return int(hit[0]) if hit.size else None


def transition_delays(
    truth: np.ndarray, processed: np.ndarray, rate_hz: float
) -> dict[str, float | None | bool]:
    """{"driving": ms or None (missed), "contact": ...}; a transition absent from the truth
    maps to False (not counted)."""
    out: dict[str, float | None | bool] = {}
    for name, code in (("driving", DRIVING), ("contact", CONTACT)):
        true = first_index(truth >= code) if code == DRIVING else first_index(truth == code)
        if true is None:
            out[name] = False
            continue
        got = first_index(processed >= code) if code == DRIVING else first_index(processed == code)
        out[name] = None if got is None else (got - true) * 1000.0 / rate_hz
    return out


def false_transitions(truth: np.ndarray, processed: np.ndarray) -> int:
    """Changes of the processed label to a class the truth is not in at that sample (a
    phantom Contact, a Driving that flickers back to Idle, ...); samples of unknown truth
    (-1) are not counted."""
    changed = np.flatnonzero(processed[1:] != processed[:-1]) + 1
    wrong = (processed[changed] != truth[changed]) & (truth[changed] >= 0)
    return int(wrong.sum())


# ---------------------------------------------------------------------------------- labellers

Labeller = Callable[[Sequence[LabelledTrial]], list[np.ndarray]]
"""Trials -> raw labels per trial (int8, one per record, -1 invalid)."""


def mlp_raw_labels(model: MlpModel, trial: LabelledTrial, chunk: int = 4096) -> np.ndarray:
    """The MLP's raw label at every cycle of a trial, as `MlpSource` computes it online
    (batch-invariant path): Idle until the window is full, -1 while a non-finite sample is in
    the window."""
    if abs(trial.rate_hz - model.rate_hz) > 1e-9 * model.rate_hz:
        raise InputError(
            f"{trial.key}: recorded at {trial.rate_hz:g} Hz, the model was trained at "
            f"{model.rate_hz:g} Hz"
        )
    sig = trial.signals
    n, w = sig.shape[0], model.window
    raw = np.full(n, IDLE, dtype=np.int8)
    if n < w:
        return raw
    win = np.lib.stride_tricks.sliding_window_view(sig, (w, len(FEATURES)))[:, 0]
    flat = win.reshape(win.shape[0], -1)
    finite = np.isfinite(flat).all(axis=1)
    out = np.empty(flat.shape[0], dtype=np.int8)
    for a in range(0, flat.shape[0], chunk):
        x = np.where(finite[a : a + chunk, None], flat[a : a + chunk], 0.0)
        out[a : a + chunk] = np.argmax(model.forward(x, batch_invariant=True), axis=1)
    out[~finite] = -1
    raw[w - 1 :] = out
    return raw


def mlp_labeller(model: MlpModel) -> Labeller:
    def run(trials: Sequence[LabelledTrial]) -> list[np.ndarray]:
        return [mlp_raw_labels(model, t) for t in trials]

    return run


def source_labeller(make: Callable[[int, float], SubtaskSource]) -> Labeller:
    """Raw labels of any SubtaskSource, stepped cycle by cycle over all trials at once (rows
    that have ended are fed their last sample again; their output is ignored)."""

    def run(trials: Sequence[LabelledTrial]) -> list[np.ndarray]:
        if not trials:
            return []
        rate = _one_rate(trials)
        b = len(trials)
        n = np.array([len(t.records) for t in trials])
        steps = int(n.max())
        if n.min() < 1:
            raise InputError("a trial without records cannot be evaluated")

        def padded(name: str, dtype: Any) -> np.ndarray:
            col = np.empty((steps, b), dtype=dtype)  # (time, row): a cycle is one row
            for i, t in enumerate(trials):
                v = t.records[name]
                col[: v.size, i] = v
                col[v.size :, i] = v[-1]
            return col

        cols = {k: padded(k, np.float64) for k in ("t_s", "x_m", *FEATURES)}
        truth = padded("truth", np.int8)
        src = make(b, rate)
        src.reset()
        raw = np.empty((steps, b), dtype=np.int8)
        for k in range(steps):
            src.update(Observation(truth=truth[k], **{name: c[k] for name, c in cols.items()}))
            raw[k] = np.where(src.valid, src.raw, -1)
        return [raw[: n[i], i].copy() for i in range(b)]

    return run


def recorded_labeller(trials: Sequence[LabelledTrial]) -> list[np.ndarray]:
    """The raw labels the loop recorded (what ran online)."""
    return [t.records["raw_label"].astype(np.int8) for t in trials]


def _one_rate(trials: Sequence[LabelledTrial]) -> float:
    rates = sorted({t.rate_hz for t in trials})
    if len(rates) != 1:
        raise InputError(f"trials at different rates {rates}: evaluate one rate at a time")
    return rates[0]


def process(
    raw: Sequence[np.ndarray], rate_hz: float, loop: LoopConfig | None = None
) -> list[np.ndarray]:
    """Processed labels: each trial's raw labels through its own fresh SubtaskProcessor (the
    loop's vote and hold), all trials stepped together."""
    cfg = loop or LoopConfig(rate_hz=rate_hz)
    b = len(raw)
    if b == 0:
        return []
    n = np.array([r.size for r in raw])
    proc = SubtaskProcessor.for_rate(b, rate_hz, cfg.settings.vote_s, cfg.settings.hold_s)
    proc.reset()
    pad = np.full((b, int(n.max())), IDLE, dtype=np.int8)
    for i, r in enumerate(raw):
        pad[i, : r.size] = r
    out = np.empty_like(pad)
    for k in range(pad.shape[1]):
        out[:, k] = proc.step(pad[:, k])
    return [out[i, : n[i]].copy() for i in range(b)]


# ---------------------------------------------------------------------------------- evaluate


@dataclass
class TrialResult:
    key: str
    condition: str
    samples: int  # counted samples
    raw_accuracy: float
    processed_accuracy: float
    delays_ms: dict[str, float | None | bool]
    false_transitions: int = 0  # of the processed labels (false_transitions)


@dataclass
class Evaluation:
    source: str
    raw: dict[str, ClassMetrics]  # "overall" and each condition
    processed: dict[str, ClassMetrics]
    delays: dict[str, DelayStats]
    delays_by_condition: dict[str, dict[str, DelayStats]]
    trials: list[TrialResult] = field(default_factory=list)
    raw_labels: list[np.ndarray] = field(default_factory=list, repr=False)
    processed_labels: list[np.ndarray] = field(default_factory=list, repr=False)

    def to_json(self) -> dict[str, Any]:
        """{"raw": {"overall": M, "by_condition": {...}}, "processed": {...},
        "delay_ms": {"driving": D, "contact": D}}."""

        def block(m: dict[str, ClassMetrics]) -> dict[str, Any]:
            return {
                "overall": m["overall"].to_dict(),
                "by_condition": {k: v.to_dict() for k, v in m.items() if k != "overall"},
            }

        return {
            "raw": block(self.raw),
            "processed": block(self.processed),
            "delay_ms": {k: v.to_dict() for k, v in self.delays.items()},
            "false_transitions": sum(t.false_transitions for t in self.trials),
        }


def evaluate(
    trials: Sequence[LabelledTrial],
    labeller: Labeller,
    *,
    source: str = "mlp",
    whole_trial: bool = False,
    loop: LoopConfig | None = None,
) -> Evaluation:
    """Raw labels from `labeller`, processed as in the loop, compared with the true labels."""
    if not trials:
        raise InputError("no trials to evaluate")
    rate = _one_rate(trials)
    raws = labeller(trials)
    procs = process(raws, rate, loop)
    conds = sorted({t.condition for t in trials})
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
        c: [] for c in ["overall", *conds]
    }
    delays: dict[str, list[float | None]] = {"driving": [], "contact": []}
    by_cond: dict[str, dict[str, list[float | None]]] = {
        c: {"driving": [], "contact": []} for c in conds
    }
    results = []
    for t, raw, proc in zip(trials, raws, procs, strict=True):
        end = len(t.records) if whole_trial else t.end
        truth = t.labels[:end]
        known = truth >= 0
        item = (truth[known], raw[:end][known], proc[:end][known])
        parts["overall"].append(item)
        parts[t.condition].append(item)
        d = transition_delays(t.labels, proc, t.rate_hz)
        for name in delays:
            value = d[name]
            if value is not False:
                assert not isinstance(value, bool)
                delays[name].append(value)
                by_cond[t.condition][name].append(value)
        n = int(known.sum())
        results.append(
            TrialResult(
                key=t.key,
                condition=t.condition,
                samples=n,
                raw_accuracy=float((item[0] == item[1]).mean()) if n else 0.0,
                processed_accuracy=float((item[0] == item[2]).mean()) if n else 0.0,
                delays_ms=d,
                false_transitions=false_transitions(t.labels[:end], proc[:end]),
            )
        )

    def metrics(which: int) -> dict[str, ClassMetrics]:
        return {
            c: classification_metrics(
                np.concatenate([p[0] for p in items]), np.concatenate([p[which] for p in items])
            )
            for c, items in parts.items()
        }

    return Evaluation(
        source=source,
        raw=metrics(1),
        processed=metrics(2),
        delays={k: delay_stats(v) for k, v in delays.items()},
        delays_by_condition={
            c: {k: delay_stats(v) for k, v in d.items()} for c, d in by_cond.items()
        },
        trials=results,
        raw_labels=list(raws),
        processed_labels=procs,
    )


def format_table(ev: Evaluation) -> str:
    """The paper's Table layout: controller, accuracy, F1, confusion (%), raw and processed."""
    lines = []
    short = [n[0].upper() for n in NAMES]
    for title, block in (("processed", ev.processed), ("raw", ev.raw)):
        lines.append(f"{ev.source}: {title} labels (%, confusion rows = actual)")
        lines.append(
            f"{'condition':>10} {'accuracy':>9} {'F1':>7}   {'':>2} "
            + " ".join(f"{s:>6}" for s in short)
        )
        for cond, m in block.items():
            for r in range(N_CLASSES):
                head = (
                    f"{cond:>10} {m.accuracy * 100:9.2f} {m.f1_weighted * 100:7.2f}"
                    if r == 0
                    else " " * 27
                )
                cells = " ".join(f"{v * 100:6.2f}" for v in m.confusion[r])
                lines.append(f"{head}   {short[r]:>2} {cells}")
        lines.append("")
    lines.append("detection delay, processed label - true onset (ms)")
    lines.append(
        f"{'condition':>10} {'transition':>10} {'median':>8} {'mean':>8} {'p90':>8} {'misses':>6}"
    )

    def cell(x: float | None) -> str:
        return f"{x:8.1f}" if x is not None else f"{'-':>8}"

    rows = [("overall", ev.delays), *ev.delays_by_condition.items()]
    for cond, stats in rows:
        for name, s in stats.items():
            lines.append(
                f"{cond:>10} {name:>10} {cell(s.median)} {cell(s.mean)} {cell(s.p90)} {s.misses:6d}"
            )
    return "\n".join(lines)
