"""The trial table: one row per trial attempt, whether it counts, why not, and its metrics.

    from analysis.trials import TrialMeta, evaluate_trial, mark_superseded
    result = evaluate_trial(meta, records, onsets)     # one attempt
    rows = mark_superseded([r.row for r in results])   # a later valid attempt wins its slot

A trial counts (`valid`) when it completed, was not marked invalid, reached the target depth,
has Driving and Contact segments the metrics accept, and no later attempt of its slot counts.
Otherwise `exclusion_reason` says why, the first of: not completed (aborted, faulted, ...),
marked invalid, no samples, ended before the target, the metrics' own complaint, superseded.
The metrics are those of `phrilab metrics` (analysis.metrics), on the records up to the target
(RETRACT), segmented by the best onset labels when the trial has them (manual > truth > auto,
as in Review), else by the records' own per-sample labels (ground truth when simulated, else
the processed label). Every source (a simulated study, the station database, an export)
builds TrialMeta and calls these, so all of them agree.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from analysis.metrics import (
    METRIC_KEYS,
    METRIC_MEANINGS,
    METRIC_UNITS,
    PAPER,
    MetricsConfig,
    Segments,
    TrialSignals,
    find_segments,
    signals_from_records,
    signals_metrics,
)
from controller import subtask
from controller.errors import InputError
from controller.wire import TrialPhase, target_index

ONSET_TOLERANCE_S: Final = 1e-6
"""A record counts as at or after an onset if its t_s is no more than this before it (float
sums make 0.548 come out as 0.5480000000000004); the importer and Review use the same."""

COMPLETED: Final = "completed"
"""Trial status of a trial that ran to its end (the database's; a simulation's "done")."""
PENDING: Final = "pending"
"""Trial status of an attempt not run yet."""


@dataclass(frozen=True, slots=True)
class Onset:
    """A subtask onset from a label: the loop cycle (records' seq) and/or the time (t_s, s)."""

    seq: int | None
    t_s: float | None
    source: str  # manual, truth or auto

    def index(self, records: np.ndarray) -> int:
        """Index of the first record at or after the onset (by seq when it has one)."""
        if self.seq is not None:
            return int(np.searchsorted(records["seq"], self.seq))
        if self.t_s is None:
            raise InputError("an onset label has neither seq nor t_s")
        return int(np.searchsorted(records["t_s"], self.t_s - ONSET_TOLERANCE_S))


@dataclass(frozen=True, slots=True)
class TrialMeta:
    """Who, what and how of one trial attempt, from whichever source holds it.

    slot and rep are 1-based (the database's slot + 1); status is the database's trial status
    (pending, armed, running, completed, aborted, faulted).
    """

    participant: str
    session: int
    condition: str
    slot: int
    attempt: int
    status: str
    trial_id: int
    rep: int | None = None
    invalid: bool = False
    invalid_reason: str | None = None
    status_reason: str | None = None  # why it was aborted or faulted, when known
    subtask_source: str | None = None  # oracle, rules, model (or the model file's name)
    model_sha256: str | None = None
    simulated: bool = False
    n_gaps: int = 0


@dataclass(frozen=True, slots=True)
class Column:
    """A column of an output table: name, type (int, float, bool, text), unit, meaning."""

    name: str
    kind: str
    unit: str
    meaning: str


def _metric_columns() -> tuple[Column, ...]:
    return tuple(
        Column(
            k,
            "float",
            METRIC_UNITS.get(k, ""),
            METRIC_MEANINGS.get(k, f"metric {k} of analysis.metrics (docs/metrics.md)")
            + "; empty when it cannot be computed",
        )
        for k in METRIC_KEYS
    )


TRIAL_COLUMNS: Final = (
    Column("participant", "text", "", "participant code"),
    Column("session", "int", "", "session id (database); a simulated study: participant number"),
    Column("condition", "text", "", "admittance condition the attempt ran"),
    Column("slot", "int", "", "position in the session's trial order, 1-based"),
    Column("attempt", "int", "", "attempt at this slot, 1-based (a redo is a new attempt)"),
    Column("valid", "bool", "", "the attempt counts in the statistics"),
    Column("exclusion_reason", "text", "", "why it does not count; empty when valid"),
    Column(
        "subtask_source",
        "text",
        "",
        "what labelled the subtasks in the loop: oracle (simulation ground truth), rules, "
        "model (the classifier), or a model file",
    ),
    Column(
        "model_sha256", "text", "", "SHA-256 of the classifier model in the loop; empty if none"
    ),
    *_metric_columns(),
    Column("trial_id", "int", "", "trial id (database; a simulated study: its trial number)"),
    Column("rep", "int", "", "repetition of the condition within the session, 1-based"),
    Column("status", "text", "", "pending, armed, running, completed, aborted or faulted"),
    Column(
        "segment_source",
        "text",
        "",
        "where the Driving and Contact onsets came from: a label (manual, truth, auto) or the "
        "records' per-sample labels (truth column, processed label)",
    ),
    Column("t_driving_s", "float", "s", "Driving onset t_d, time since arm"),
    Column("t_contact_s", "float", "s", "Contact onset t_c, time since arm"),
    Column("t_target_s", "float", "s", "target depth reached (RETRACT shown), time since arm"),
    Column("n_samples", "int", "", "records of the attempt"),
    Column("n_gaps", "int", "", "ranges of loop cycles the recorder could not store"),
    Column("simulated", "bool", "", "the attempt was simulated"),
)
"""The trial table's columns, in file order: the issue's columns first, then every metric
key of `phrilab metrics --json` (same names and units), then provenance."""

TRIAL_COLUMN_NAMES: Final = tuple(c.name for c in TRIAL_COLUMNS)


@dataclass
class TrialResult:
    """One evaluated attempt: its table row and, when the metrics were computed, the records
    up to the target with the segments that were used (for figures)."""

    row: dict[str, Any]
    records: np.ndarray | None = None  # the whole attempt (for the sample time plot)
    signals: TrialSignals | None = None  # up to the target, as analysed
    segments: Segments | None = None
    arm_index: int = 0  # first record with START shown (phase ARMED or later)
    meta: TrialMeta | None = field(default=None, repr=False)

    @property
    def valid(self) -> bool:
        return bool(self.row["valid"])


def t_since_arm(records: np.ndarray) -> np.ndarray:
    """Seconds since the attempt was armed: t_s minus the t_s of its first record (the
    controller tags records with the trial from the arm command on)."""
    t = records["t_s"].astype(np.float64)
    return t - t[0] if t.size else t


def _not_completed_reason(meta: TrialMeta) -> str:
    status = meta.status
    if status in ("aborted", "faulted"):
        return status + (f": {meta.status_reason}" if meta.status_reason else "")
    return f"not finished (status {status})"


def _target_index(records: np.ndarray) -> int | None:
    return target_index(records["phase"])


def analysed_signals(
    records: np.ndarray, onsets: dict[str, Onset] | None = None
) -> tuple[TrialSignals, str]:
    """The part of a trial the metrics see, and where its segments came from.

    records: controller.wire.RECORD_DTYPE of one attempt; onsets: "driving" and "contact"
    labels (the best of each) or None. Up to the first record at the target (RETRACT); with
    both onsets, labelled Idle before Driving, Driving up to Contact and Contact after;
    otherwise the records' own labels (signals_from_records). Raises InputError when the
    target was never reached or the onsets are out of order.
    """
    end = _target_index(records)
    if end is None:
        raise InputError("ended before the target depth")
    if onsets and "driving" in onsets and "contact" in onsets:
        i_d = onsets["driving"].index(records)
        i_c = onsets["contact"].index(records)
        if not i_d < i_c < end:
            raise InputError(
                f"onset labels out of order (Driving at record {i_d}, Contact at record {i_c}, "
                f"target at record {end})"
            )
        part = records[:end]
        label = np.full(end, subtask.IDLE, dtype=np.int64)
        label[i_d:i_c] = subtask.DRIVING
        label[i_c:] = subtask.CONTACT
        source = onsets["driving"].source
        if onsets["contact"].source != source:
            source = f"{source}/{onsets['contact'].source}"
        signals = TrialSignals(
            t_s=part["t_s"].astype(float),
            v_mps=part["v_mps"].astype(float),
            f_h_n=part["f_h_n"].astype(float),
            f_int_n=part["f_int_n"].astype(float),
            label=label,
        )
        return signals, f"{source} label"
    has_truth = bool((records["truth"] >= 0).any())
    return signals_from_records(records), "truth column" if has_truth else "processed label"


def evaluate_trial(
    meta: TrialMeta,
    records: np.ndarray | None,
    onsets: dict[str, Onset] | None = None,
    config: MetricsConfig = PAPER,
) -> TrialResult:
    """The trial table row of one attempt (superseded attempts are marked by mark_superseded).

    records: the attempt's controller.wire.RECORD_DTYPE records (None or empty: none stored).
    """
    row: dict[str, Any] = {c.name: None for c in TRIAL_COLUMNS}
    row.update(
        participant=meta.participant,
        session=meta.session,
        condition=meta.condition,
        slot=meta.slot,
        attempt=meta.attempt,
        subtask_source=meta.subtask_source,
        model_sha256=meta.model_sha256,
        trial_id=meta.trial_id,
        rep=meta.rep,
        status=meta.status,
        n_samples=0 if records is None else len(records),
        n_gaps=meta.n_gaps,
        simulated=meta.simulated,
    )
    result = TrialResult(row, meta=meta)
    reasons: list[str] = []
    if meta.status != COMPLETED:
        reasons.append(_not_completed_reason(meta))
    if meta.invalid:
        reasons.append(f"marked invalid: {meta.invalid_reason or 'no reason given'}")
    if records is None or len(records) == 0:
        reasons.append("no samples recorded")
    elif meta.status == COMPLETED:
        _add_metrics(result, records, onsets, config, reasons)
    row["valid"] = not reasons
    row["exclusion_reason"] = "; ".join(reasons) if reasons else None
    return result


def _add_metrics(
    result: TrialResult,
    records: np.ndarray,
    onsets: dict[str, Onset] | None,
    config: MetricsConfig,
    reasons: list[str],
) -> None:
    row = result.row
    t = t_since_arm(records)
    result.records = records
    armed = np.flatnonzero(records["phase"] >= TrialPhase.ARMED)
    result.arm_index = int(armed[0]) if armed.size else 0
    end = _target_index(records)
    if end is not None:
        row["t_target_s"] = float(t[end])
    try:
        signals, row["segment_source"] = analysed_signals(records, onsets)
        seg = find_segments(signals.label)
        metrics = signals_metrics(signals, config)
    except InputError as exc:
        reasons.append(str(exc) if end is None else f"metrics: {exc}")
        return
    row["t_driving_s"] = float(t[seg.driving_start])
    row["t_contact_s"] = float(t[seg.contact_start])
    row.update(metrics.to_dict())
    result.signals, result.segments = signals, seg


def mark_superseded(results: Sequence[TrialResult]) -> list[TrialResult]:
    """Exclude a valid attempt when a later attempt of the same session and slot is valid too
    (the redo counts). Changes the rows in place and returns the results."""
    latest: dict[tuple[Any, Any], int] = {}
    for r in results:
        if r.valid:
            key = (r.row["session"], r.row["slot"])
            latest[key] = max(latest.get(key, 0), int(r.row["attempt"]))
    for r in results:
        key = (r.row["session"], r.row["slot"])
        if r.valid and int(r.row["attempt"]) < latest[key]:
            r.row["valid"] = False
            r.row["exclusion_reason"] = f"superseded by attempt {latest[key]}"
    return list(results)


def excluded(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The excluded attempts as {participant, session, condition, slot, attempt, reason,
    trial_id}; attempts still pending (not run yet) are not excluded, only not there yet."""
    return [
        {
            "participant": r["participant"],
            "session": r["session"],
            "condition": r["condition"],
            "slot": r["slot"],
            "attempt": r["attempt"],
            "reason": r["exclusion_reason"],
            "trial_id": r["trial_id"],
        }
        for r in rows
        if not r["valid"] and r["status"] != PENDING
    ]


def arrow_table(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> Any:
    """rows as a pyarrow Table with typed columns in `columns` order, each field carrying its
    unit and meaning as metadata (what Parquet files keep)."""
    import pyarrow as pa

    types = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_(), "text": pa.string()}
    schema = pa.schema(
        [
            pa.field(c.name, types[c.kind], metadata={"unit": c.unit, "meaning": c.meaning})
            for c in columns
        ]
    )
    return pa.table({c.name: [r.get(c.name) for r in rows] for c in columns}, schema=schema)


def trial_table_arrow(rows: Sequence[dict[str, Any]]) -> Any:
    """The trial table as a pyarrow Table (TRIAL_COLUMNS, with units and meanings)."""
    return arrow_table(rows, TRIAL_COLUMNS)


__all__ = [
    "COMPLETED",
    "TRIAL_COLUMNS",
    "TRIAL_COLUMN_NAMES",
    "Column",
    "Onset",
    "TrialMeta",
    "TrialResult",
    "analysed_signals",
    "arrow_table",
    "evaluate_trial",
    "excluded",
    "mark_superseded",
    "t_since_arm",
    "trial_table_arrow",
]
