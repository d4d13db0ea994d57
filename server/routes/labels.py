"""/api/trials/{id}/labels: subtask onsets of a recorded trial.

    GET    /api/trials/{id}/labels                -> TrialLabels (every label, the best of each
                                                     subtask, the trial's time range)
    POST   /api/trials/{id}/labels     LabelCreate -> 201 TrialLabels (a manual onset)
    DELETE /api/trials/{id}/labels/{label_id:int}      -> TrialLabels (manual labels only)
    POST   /api/trials/{id}/labels/auto           -> AutoLabels (suggested onsets, stored as
                                                     `auto` labels; earlier auto labels replaced)

Several sources label the same subtask; the one that counts is `server.models.best_labels`
(manual, then truth, then auto; the newest within a source): GET /api/trials/{id}/metrics
(server/routes/trials.py) uses those onsets.

Bad input is a 4xx naming the problem: 404 unknown trial or label, 409 a trial without
samples or a label that may not be deleted, 422 an onset outside the trial or out of order.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter
from sqlalchemy import delete, select

from analysis.labels import suggest_onsets
from controller import __version__
from controller.errors import InputError
from server.deps import SessionDep
from server.errors import Conflict, NotFound
from server.models import Label, LabelSource, Subtask, Trial, best_labels
from server.onsets import onset_s, recorded, seq_at
from server.samples import load_samples
from server.schemas import AutoLabels, Id, LabelCreate, LabelPublic, TrialLabels
from server.views import find_trial

router = APIRouter(prefix="/trials", tags=["labels"])

AUTO_AUTHOR = f"phrilab {__version__} analysis.labels.suggest_onsets"
MANUAL_AUTHOR = "operator"


# ---------------------------------------------------------------------------- helpers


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


# ---------------------------------------------------------------------------- routes


@router.get("/{trial_id:int}/labels", response_model=TrialLabels)
def list_labels(trial_id: Id, db: SessionDep) -> TrialLabels:
    return _trial_labels(db, find_trial(db, trial_id))


@router.post("/{trial_id:int}/labels", response_model=TrialLabels, status_code=201)
def create_label(trial_id: Id, body: LabelCreate, db: SessionDep) -> TrialLabels:
    trial = find_trial(db, trial_id)
    records = recorded(db, trial)
    t_first, t_last = float(records["t_s"][0]), float(records["t_s"][-1])
    if not t_first <= body.onset_t_s <= t_last:
        raise InputError(
            f"onset_t_s: {body.onset_t_s:.6f} s is outside trial {trial_id}, which runs from "
            f"{t_first:.6f} to {t_last:.6f} s"
        )
    best = best_labels(db, [trial_id])[trial_id]
    if body.subtask is Subtask.DRIVING and Subtask.CONTACT in best:
        contact_s = onset_s(best[Subtask.CONTACT], records)
        if body.onset_t_s >= contact_s:
            raise InputError(
                f"onset_t_s: a Driving onset at {body.onset_t_s:.6f} s would not be before the "
                f"Contact onset at {contact_s:.6f} s ({best[Subtask.CONTACT].source.value}): "
                "move the Contact onset first"
            )
    if body.subtask is Subtask.CONTACT and Subtask.DRIVING in best:
        driving_s = onset_s(best[Subtask.DRIVING], records)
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
            onset_seq=seq_at(records, body.onset_t_s),
            source=LabelSource.MANUAL,
            author=body.author or MANUAL_AUTHOR,
            note=body.note,
        )
    )
    db.commit()
    return _trial_labels(db, trial, records)


@router.delete("/{trial_id:int}/labels/{label_id:int}", response_model=TrialLabels)
def delete_label(trial_id: Id, label_id: Id, db: SessionDep) -> TrialLabels:
    trial = find_trial(db, trial_id)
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


@router.post("/{trial_id:int}/labels/auto", response_model=AutoLabels)
def suggest_labels(trial_id: Id, db: SessionDep) -> AutoLabels:
    trial = find_trial(db, trial_id)
    records = recorded(db, trial)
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
            onset_seq=seq_at(records, onset),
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
