"""/api/trials: attempts of a session's slots, and the actions on them.

    GET   /api/trials?session_id=&status=            -> TrialsPublic
    GET   /api/trials/{id}                           -> TrialDetail (labels, gaps, seq range)
    PATCH /api/trials/{id}          TrialUpdate      -> TrialPublic (notes, invalid + reason)
    POST  /api/trials/{id}/arm      TrialArm?        -> TrialPublic (armed; the prompt shows START)
    POST  /api/trials/{id}/abort    TrialAbort?      -> TrialPublic (aborted, attempt kept)
    POST  /api/trials/{id}/end                       -> TrialPublic (completed now)
    POST  /api/trials/{id}/redo     TrialRedo?       -> 201 TrialPublic (the new attempt)
    POST  /api/trials/{id}/invalidate TrialInvalidate -> TrialPublic
    GET   /api/trials/{id}/events                    -> EventsPublic
    GET   /api/trials/{id}/samples?fields=t_s,f_h_n&max_points=2000   -> SamplesPublic
    GET   /api/trials/{id}/metrics                   -> TrialMetricsPublic (the paper's metrics)

Arming while another trial is armed or running is 409; an unreachable controller is 503.

The metrics use the best onset labels (server/routes/labels.py): Driving = Driving onset ..
Contact onset, Contact = Contact onset .. target reached (the first record whose phase is
TARGET or later, where RETRACT appeared), as `analysis.metrics`; 409 without both labels or
for a trial that never reached the target, 422 for onsets out of order.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query
from sqlalchemy import func, select

from analysis.metrics import METRIC_UNITS, trial_metrics
from analysis.trials import Onset, TrialMeta, evaluate_trial
from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import RECORD_DTYPE, target_index
from server.deps import SessionDep, TrialServiceDep
from server.errors import Conflict
from server.models import Event, SampleChunk, Subtask, Trial, TrialStatus, best_labels
from server.onsets import onset_index, onset_s, recorded
from server.samples import load_samples, sample_gaps
from server.schemas import (
    INT64_MAX,
    EventPublic,
    EventsPublic,
    GapPublic,
    Id,
    LabelPublic,
    SamplesPublic,
    TrialAbort,
    TrialArm,
    TrialDetail,
    TrialInvalidate,
    TrialMetricsPublic,
    TrialPublic,
    TrialRedo,
    TrialsPublic,
    TrialUpdate,
)
from server.views import find_trial, is_latest, trial_public

router = APIRouter(prefix="/trials", tags=["trials"])

DEFAULT_FIELDS = "seq,t_s,x_m,v_mps,f_int_n,f_h_n,b_nspm,alpha,depth_m,label,truth,phase"


@router.get("", response_model=TrialsPublic)
def list_trials(
    db: SessionDep,
    session_id: Id | None = None,
    status: TrialStatus | None = None,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 500,
) -> TrialsPublic:
    query = select(Trial)
    if session_id is not None:
        query = query.where(Trial.session_id == session_id)
    if status is not None:
        query = query.where(Trial.status == status)
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = list(
        db.scalars(
            query.order_by(Trial.session_id, Trial.slot, Trial.attempt).offset(offset).limit(limit)
        )
    )
    newest = {
        (sid, slot): attempt
        for sid, slot, attempt in db.execute(
            select(Trial.session_id, Trial.slot, func.max(Trial.attempt))
            .where(Trial.session_id.in_({t.session_id for t in rows}))
            .group_by(Trial.session_id, Trial.slot)
        )
    }
    data = [trial_public(t, newest.get((t.session_id, t.slot)) == t.attempt) for t in rows]
    return TrialsPublic(data=data, count=count)


@router.get("/{trial_id:int}", response_model=TrialDetail)
def read_trial(trial_id: Id, db: SessionDep) -> TrialDetail:
    trial = find_trial(db, trial_id)
    first, last = db.execute(
        select(func.min(SampleChunk.first_seq), func.max(SampleChunk.last_seq)).where(
            SampleChunk.trial_id == trial_id
        )
    ).one()
    return TrialDetail.model_validate(
        {
            **trial_public(trial, is_latest(db, trial)).model_dump(),
            "labels": [LabelPublic.model_validate(label) for label in trial.labels],
            "gaps": [GapPublic.model_validate(g) for g in sample_gaps(db, trial_id)],
            "first_seq": first,
            "last_seq": last,
        }
    )


@router.patch("/{trial_id:int}", response_model=TrialPublic)
def update_trial(trial_id: Id, body: TrialUpdate, service: TrialServiceDep) -> TrialPublic:
    return service.update(trial_id, body)


@router.post("/{trial_id:int}/arm", response_model=TrialPublic)
def arm_trial(trial_id: Id, service: TrialServiceDep, body: TrialArm | None = None) -> TrialPublic:
    return service.arm(trial_id, body or TrialArm())


@router.post("/{trial_id:int}/abort", response_model=TrialPublic)
def abort_trial(
    trial_id: Id, service: TrialServiceDep, body: TrialAbort | None = None
) -> TrialPublic:
    return service.abort(trial_id, (body or TrialAbort()).reason)


@router.post("/{trial_id:int}/end", response_model=TrialPublic)
def end_trial(trial_id: Id, service: TrialServiceDep) -> TrialPublic:
    return service.end(trial_id)


@router.post("/{trial_id:int}/redo", response_model=TrialPublic, status_code=201)
def redo_trial(
    trial_id: Id, service: TrialServiceDep, body: TrialRedo | None = None
) -> TrialPublic:
    return service.redo(trial_id, body or TrialRedo())


@router.post("/{trial_id:int}/invalidate", response_model=TrialPublic)
def invalidate_trial(trial_id: Id, body: TrialInvalidate, service: TrialServiceDep) -> TrialPublic:
    return service.invalidate(trial_id, body.reason)


@router.get("/{trial_id:int}/events", response_model=EventsPublic)
def trial_events(
    trial_id: Id,
    db: SessionDep,
    limit: Annotated[int, Query(ge=1, le=10000)] = 1000,
) -> EventsPublic:
    find_trial(db, trial_id)
    query = select(Event).where(Event.trial_id == trial_id)
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(Event.seq.is_(None), Event.seq, Event.id).limit(limit))
    return EventsPublic(data=[EventPublic.model_validate(e) for e in rows], count=count)


@router.get("/{trial_id:int}/samples", response_model=SamplesPublic)
def trial_samples(
    trial_id: Id,
    db: SessionDep,
    fields: Annotated[str, Query(description="comma-separated record fields")] = DEFAULT_FIELDS,
    max_points: Annotated[int, Query(ge=2, le=100_000)] = 2000,
) -> SamplesPublic:
    trial = find_trial(db, trial_id)
    names = [f.strip() for f in fields.split(",") if f.strip()]
    unknown = [n for n in names if n not in (RECORD_DTYPE.names or ())]
    if unknown or not names:
        raise InputError(
            f"fields: unknown record field(s) {', '.join(unknown) or '(none given)'} "
            f"(known: {', '.join(RECORD_DTYPE.names or ())})"
        )
    records = load_samples(db, trial_id)
    stride = max(1, math.ceil(len(records) / max_points))
    picked = records[::stride]
    columns: dict[str, list[float | int | None]] = {}
    for name in names:
        column = picked[name]
        if np.issubdtype(column.dtype, np.floating):
            columns[name] = [float(v) if math.isfinite(v) else None for v in column.tolist()]
        else:
            columns[name] = [int(v) for v in column.tolist()]
    return SamplesPublic(
        trial_id=trial_id, n_samples=trial.n_samples, stride=stride, columns=columns
    )


@router.get("/{trial_id:int}/metrics", response_model=TrialMetricsPublic)
def read_metrics(trial_id: Id, db: SessionDep) -> TrialMetricsPublic:
    trial = find_trial(db, trial_id)
    records = recorded(db, trial)
    reached = target_index(records["phase"])
    if reached is None:
        why = trial.incomplete_reason or trial.status.value
        raise Conflict(
            f"trial {trial_id} never reached the target depth ({why}): "
            "the Contact metrics need the drilling to the target, and analysis excludes it"
        )
    best = best_labels(db, [trial_id])[trial_id]
    missing = [s.value for s in (Subtask.DRIVING, Subtask.CONTACT) if s not in best]
    if missing:
        raise Conflict(
            f"trial {trial_id} has no {' or '.join(missing)} onset label: set one in the "
            "trial review, or suggest auto labels"
        )
    end = reached
    i_driving = onset_index(records, best[Subtask.DRIVING])
    i_contact = onset_index(records, best[Subtask.CONTACT])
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
    onsets: dict[str, float] = {
        "driving": onset_s(best[Subtask.DRIVING], records),
        "contact": onset_s(best[Subtask.CONTACT], records),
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
        complete=trial.status is TrialStatus.COMPLETED and not trial.incomplete_reason,
        incomplete_reason=trial.incomplete_reason
        or (None if trial.status is TrialStatus.COMPLETED else trial.status.value),
        excluded_reason=_exclusion(trial, records, best),
    )


def _exclusion(trial: Trial, records: np.ndarray, best: dict[Subtask, Any]) -> str | None:
    """Why analysis (analysis.trials, the library `phrilab analyze` uses) leaves the trial
    out, superseding attempts aside; None when it counts."""
    status = trial.status.value
    why = trial.incomplete_reason or ""
    meta = TrialMeta(
        participant="",
        session=trial.session_id,
        condition=trial.condition_name,
        slot=trial.slot + 1,
        attempt=trial.attempt,
        status=status,
        trial_id=trial.id,
        invalid=trial.invalid,
        invalid_reason=trial.invalid_reason,
        status_reason=why.removeprefix(f"{status}: ") or None,
    )
    onsets = {
        k.value: Onset(seq=v.onset_seq, t_s=v.onset_t_s, source=v.source.value)
        for k, v in best.items()
    }
    return evaluate_trial(meta, records, onsets).row["exclusion_reason"]
