"""/api/trials/{id}/labels and /metrics: subtask onsets of a recorded trial, and its metrics.

    GET    /api/trials/{id}/labels                -> TrialLabels (every label, the best of each
                                                     subtask, the trial's time range)
    POST   /api/trials/{id}/labels     LabelCreate -> 201 TrialLabels (a manual onset)
    DELETE /api/trials/{id}/labels/{label_id}      -> TrialLabels (manual labels only)
    POST   /api/trials/{id}/labels/auto           -> AutoLabels (suggested onsets, stored as
                                                     `auto` labels; earlier auto labels replaced)
    GET    /api/trials/{id}/metrics               -> TrialMetricsPublic (the paper's metrics)

Several sources label the same subtask; the one that counts is `server.models.best_labels`
(manual, then truth, then auto; the newest within a source). The metrics use those onsets:
Driving = Driving onset .. Contact onset, Contact = Contact onset .. target reached (the first
record whose phase is TARGET or later, where RETRACT appeared), as `analysis.metrics`.

Bad input is a 4xx naming the problem: 404 unknown trial or label, 409 a trial without
samples or a label that may not be deleted, 422 an onset outside the trial or out of order.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, StringConstraints
from sqlalchemy import delete, select

from analysis.labels import suggest_onsets
from analysis.metrics import METRIC_UNITS, trial_metrics
from controller import __version__
from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import TrialPhase
from server.deps import SessionDep
from server.manager import Conflict, NotFound
from server.models import Label, LabelSource, Subtask, Trial, best_labels
from server.samples import load_samples
from server.schemas import LabelPublic

router = APIRouter(prefix="/trials", tags=["labels"])

ONSET_TOLERANCE_S = 1e-6
"""A record counts as at or after an onset if its t_s is no more than this before it (the
importer's tolerance: float sums make 0.548 come out as 0.5480000000000004)."""
AUTO_AUTHOR = f"phrilab {__version__} analysis.labels.suggest_onsets"
MANUAL_AUTHOR = "operator"


# ---------------------------------------------------------------------------- schemas


class LabelCreate(BaseModel):
    """A researcher's onset of one subtask, on the trial's controller clock."""

    model_config = ConfigDict(extra="forbid")

    subtask: Subtask
    onset_t_s: Annotated[float, Field(allow_inf_nan=False, description="s (records' t_s)")]
    author: Annotated[str, StringConstraints(strip_whitespace=True, max_length=128)] | None = None
    """Who set it (initials); default `operator`."""
    note: Annotated[str, StringConstraints(max_length=2000)] | None = None


class TrialLabels(BaseModel):
    trial_id: int
    t_first_s: float | None
    """Time of the trial's first and last stored record, s (None without samples)."""
    t_last_s: float | None
    labels: list[LabelPublic]
    """Every label of the trial, oldest first."""
    best: dict[str, LabelPublic]
    """The label that counts for each subtask that has one (`driving`, `contact`)."""


class AutoLabels(BaseModel):
    trial_id: int
    suggested: dict[str, float | None]
    """The suggested onsets, s: `driving`, `contact` (None where none was found)."""
    created: list[LabelPublic]
    replaced: int
    """Earlier auto labels of the trial removed."""
    labels: TrialLabels


class TrialMetricsPublic(BaseModel):
    trial_id: int
    metrics: dict[str, float]
    """`analysis.metrics.TrialMetrics.to_dict()`: keys carry their units."""
    units: dict[str, str]
    onsets: dict[str, float]
    """`driving`, `contact` (the best labels) and `target` (RETRACT appeared), s."""
    sources: dict[str, str]
    """Source of the Driving and Contact onsets used (manual, truth or auto)."""
    label_ids: dict[str, int]
    n_samples: int
    """Records analysed (the trial's start up to the target)."""


# ---------------------------------------------------------------------------- helpers


def _trial(db: SessionDep, trial_id: int) -> Trial:
    trial = db.get(Trial, trial_id)
    if trial is None:
        raise NotFound(f"no trial with id {trial_id}")
    return trial


def _records(db: SessionDep, trial: Trial) -> np.ndarray:
    records = load_samples(db, trial.id)
    if len(records) == 0:
        raise Conflict(
            f"trial {trial.id} has no recorded samples ({trial.status.value}): "
            "there is nothing to label"
        )
    return records


def _trial_labels(db: SessionDep, trial: Trial, records: np.ndarray | None = None) -> TrialLabels:
    if records is None:
        records = load_samples(db, trial.id)
    rows = db.scalars(
        select(Label).where(Label.trial_id == trial.id).order_by(Label.created_at, Label.id)
    )
    best = best_labels(db, [trial.id])[trial.id]
    has = len(records) > 0
    return TrialLabels(
        trial_id=trial.id,
        t_first_s=float(records["t_s"][0]) if has else None,
        t_last_s=float(records["t_s"][-1]) if has else None,
        labels=[LabelPublic.model_validate(label) for label in rows],
        best={str(k.value): LabelPublic.model_validate(v) for k, v in best.items()},
    )


def _onset_index(records: np.ndarray, label: Label) -> int:
    """Index of the first record at or after the label's onset (by seq when it has one)."""
    if label.onset_seq is not None:
        return int(np.searchsorted(records["seq"], label.onset_seq))
    assert label.onset_t_s is not None  # the table's CHECK: one of the two is given
    return int(np.searchsorted(records["t_s"], label.onset_t_s - ONSET_TOLERANCE_S))


def _seq_at(records: np.ndarray, t_s: float) -> int | None:
    i = int(np.searchsorted(records["t_s"], t_s - ONSET_TOLERANCE_S))
    return int(records["seq"][i]) if i < len(records) else None


def _onset_s(label: Label, records: np.ndarray) -> float:
    if label.onset_t_s is not None:
        return float(label.onset_t_s)
    i = min(_onset_index(records, label), len(records) - 1)
    return float(records["t_s"][i])


# ---------------------------------------------------------------------------- routes


@router.get("/{trial_id}/labels", response_model=TrialLabels)
def list_labels(trial_id: int, db: SessionDep) -> TrialLabels:
    return _trial_labels(db, _trial(db, trial_id))


@router.post("/{trial_id}/labels", response_model=TrialLabels, status_code=201)
def create_label(trial_id: int, body: LabelCreate, db: SessionDep) -> TrialLabels:
    trial = _trial(db, trial_id)
    records = _records(db, trial)
    t_first, t_last = float(records["t_s"][0]), float(records["t_s"][-1])
    if not t_first <= body.onset_t_s <= t_last:
        raise InputError(
            f"onset_t_s: {body.onset_t_s:.6f} s is outside trial {trial_id}, which runs from "
            f"{t_first:.6f} to {t_last:.6f} s"
        )
    best = best_labels(db, [trial_id])[trial_id]
    if body.subtask is Subtask.DRIVING and Subtask.CONTACT in best:
        contact_s = _onset_s(best[Subtask.CONTACT], records)
        if body.onset_t_s >= contact_s:
            raise InputError(
                f"onset_t_s: a Driving onset at {body.onset_t_s:.6f} s would not be before the "
                f"Contact onset at {contact_s:.6f} s ({best[Subtask.CONTACT].source.value}): "
                "move the Contact onset first"
            )
    if body.subtask is Subtask.CONTACT and Subtask.DRIVING in best:
        driving_s = _onset_s(best[Subtask.DRIVING], records)
        if body.onset_t_s <= driving_s:
            raise InputError(
                f"onset_t_s: a Contact onset at {body.onset_t_s:.6f} s would not be after the "
                f"Driving onset at {driving_s:.6f} s ({best[Subtask.DRIVING].source.value}): "
                "move the Driving onset first"
            )
    db.add(
        Label(
            trial_id=trial_id,
            subtask=body.subtask,
            onset_t_s=body.onset_t_s,
            onset_seq=_seq_at(records, body.onset_t_s),
            source=LabelSource.MANUAL,
            author=body.author or MANUAL_AUTHOR,
            note=body.note,
        )
    )
    db.commit()
    return _trial_labels(db, trial, records)


@router.delete("/{trial_id}/labels/{label_id}", response_model=TrialLabels)
def delete_label(trial_id: int, label_id: int, db: SessionDep) -> TrialLabels:
    trial = _trial(db, trial_id)
    label = db.get(Label, label_id)
    if label is None or label.trial_id != trial_id:
        raise NotFound(f"trial {trial_id} has no label with id {label_id}")
    if label.source is not LabelSource.MANUAL:
        raise Conflict(
            f"label {label_id} is a {label.source.value} label: only manual labels can be "
            "deleted (add a manual label to override it)"
        )
    db.delete(label)
    db.commit()
    return _trial_labels(db, trial)


@router.post("/{trial_id}/labels/auto", response_model=AutoLabels)
def suggest_labels(trial_id: int, db: SessionDep) -> AutoLabels:
    trial = _trial(db, trial_id)
    records = _records(db, trial)
    suggested = suggest_onsets(records)
    gone = db.execute(
        delete(Label).where(Label.trial_id == trial_id, Label.source == LabelSource.AUTO)
    )
    created = []
    for subtask in (Subtask.DRIVING, Subtask.CONTACT):
        onset = suggested[subtask.value]
        if onset is None:
            continue
        label = Label(
            trial_id=trial_id,
            subtask=subtask,
            onset_t_s=onset,
            onset_seq=_seq_at(records, onset),
            source=LabelSource.AUTO,
            author=AUTO_AUTHOR,
        )
        db.add(label)
        created.append(label)
    db.commit()
    return AutoLabels(
        trial_id=trial_id,
        suggested=suggested,
        created=[LabelPublic.model_validate(label) for label in created],
        replaced=int(gone.rowcount or 0),  # type: ignore[attr-defined]
        labels=_trial_labels(db, trial, records),
    )


@router.get("/{trial_id}/metrics", response_model=TrialMetricsPublic)
def read_metrics(trial_id: int, db: SessionDep) -> TrialMetricsPublic:
    trial = _trial(db, trial_id)
    records = _records(db, trial)
    best = best_labels(db, [trial_id])[trial_id]
    missing = [s.value for s in (Subtask.DRIVING, Subtask.CONTACT) if s not in best]
    if missing:
        raise Conflict(
            f"trial {trial_id} has no {' or '.join(missing)} onset label: set one in the "
            "trial review, or suggest auto labels"
        )
    reached = np.flatnonzero(records["phase"] >= TrialPhase.TARGET)
    if reached.size == 0:
        raise Conflict(
            f"trial {trial_id} never reached the target depth ({trial.status.value}): "
            "the Contact metrics need the drilling to the target"
        )
    end = int(reached[0])
    i_driving = _onset_index(records, best[Subtask.DRIVING])
    i_contact = _onset_index(records, best[Subtask.CONTACT])
    if not i_driving < i_contact < end:
        raise InputError(
            f"trial {trial_id}: the onsets are out of order (Driving at record {i_driving}, "
            f"Contact at record {i_contact}, target at record {end}): correct the labels"
        )
    part = records[:end]
    label = np.full(end, IDLE, dtype=np.int8)
    label[i_driving:i_contact] = DRIVING
    label[i_contact:] = CONTACT
    metrics = trial_metrics(part["t_s"], part["v_mps"], part["f_h_n"], part["f_int_n"], label)
    onsets: dict[str, Any] = {
        "driving": _onset_s(best[Subtask.DRIVING], records),
        "contact": _onset_s(best[Subtask.CONTACT], records),
        "target": float(records["t_s"][end]),
    }
    return TrialMetricsPublic(
        trial_id=trial_id,
        metrics=metrics.to_dict(),
        units=dict(METRIC_UNITS),
        onsets=onsets,
        sources={k.value: v.source.value for k, v in best.items()},
        label_ids={k.value: v.id for k, v in best.items()},
        n_samples=end,
    )
