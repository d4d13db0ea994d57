"""Reading sessions and trials: the API's views of them (SessionPublic, SessionDetail,
TrialPublic, with the progress worked out) and the lookups the services and routes share."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload

from server.errors import NotFound
from server.models import (
    ACTIVE_SESSION,
    UNFINISHED_TRIAL,
    RequeueRule,
    StudySession,
    Trial,
    TrialStatus,
)
from server.schemas import SessionDetail, SessionPublic, TrialPublic


def columns(row: Any) -> dict[str, Any]:
    """A row's table columns by name."""
    return {c.key: getattr(row, c.key) for c in row.__table__.columns}


def trial_public(trial: Trial, latest: bool) -> TrialPublic:
    return TrialPublic.model_validate({**columns(trial), "latest": latest})


def latest_attempts(trials: list[Trial]) -> dict[int, Trial]:
    """The newest attempt of each slot, by slot."""
    latest: dict[int, Trial] = {}
    for trial in trials:
        held = latest.get(trial.slot)
        if held is None or trial.attempt > held.attempt:
            latest[trial.slot] = trial
    return latest


def counts(trial: Trial) -> bool:
    """Whether an attempt fills its slot: completed, valid and it reached the target."""
    return (
        trial.status is TrialStatus.COMPLETED and not trial.invalid and not trial.incomplete_reason
    )


def queue_order(trials: list[Trial], rule: RequeueRule) -> list[Trial]:
    """Pending newest attempts in the order they are to be armed: slot order for `next` (a
    re-queued slot runs before the slots after it); for `end` every first attempt in slot order,
    then the re-queued ones in the order they were queued."""
    latest = latest_attempts(trials)
    pending = [t for t in latest.values() if t.status is TrialStatus.PENDING]
    if rule is RequeueRule.END:
        return sorted(pending, key=lambda t: (t.attempt > 1, t.id if t.attempt > 1 else t.slot))
    return sorted(pending, key=lambda t: t.slot)


def progress(session: StudySession) -> dict[str, Any]:
    """current_slot, n_slots, n_completed, next_trial_id, next_slot, missing_slots,
    active_trial_id of a loaded session."""
    n_slots = len(session.condition_order)
    trials = list(session.trials)
    latest = latest_attempts(trials)
    done = [slot in latest and counts(latest[slot]) for slot in range(n_slots)]
    current = next((slot for slot in range(n_slots) if not done[slot]), n_slots)
    queue = queue_order(trials, RequeueRule(session.protocol.requeue))
    active = [t.id for t in trials if t.status in UNFINISHED_TRIAL]
    return {
        "current_slot": current,
        "n_slots": n_slots,
        "n_completed": sum(done),
        "next_trial_id": queue[0].id if queue else None,
        "next_slot": queue[0].slot if queue else None,
        "missing_slots": [slot for slot in range(n_slots) if not done[slot]],
        "active_trial_id": active[0] if active else None,
    }


def session_public(session: StudySession) -> SessionPublic:
    return SessionPublic.model_validate(
        {
            **columns(session),
            **progress(session),
            "participant_code": session.participant.code,
            "protocol_name": session.protocol.name,
        }
    )


def session_detail(session: StudySession) -> SessionDetail:
    latest = {t.id for t in latest_attempts(list(session.trials)).values()}
    return SessionDetail.model_validate(
        {
            **session_public(session).model_dump(),
            "trials": [trial_public(t, t.id in latest) for t in session.trials],
        }
    )


def is_latest(s: Session, trial: Trial) -> bool:
    """Whether the trial is the newest attempt of its slot."""
    newest = s.scalar(
        select(func.max(Trial.attempt)).where(
            Trial.session_id == trial.session_id, Trial.slot == trial.slot
        )
    )
    return trial.attempt == newest


def session_query() -> Any:
    """Sessions with their trials, participant and protocol loaded."""
    return select(StudySession).options(
        selectinload(StudySession.trials),
        selectinload(StudySession.participant),
        selectinload(StudySession.protocol),
    )


def find_trial(s: Session, trial_id: int) -> Trial:
    trial = s.get(Trial, trial_id)
    if trial is None:
        raise NotFound(f"no trial with id {trial_id}")
    return trial


def find_session(s: Session, session_id: int) -> StudySession:
    session = s.scalar(session_query().where(StudySession.id == session_id))
    if session is None:
        raise NotFound(f"no session with id {session_id}")
    return session


def active_session(s: Session, station: str) -> StudySession | None:
    """The station's running or paused session (the newest, should there be more)."""
    return s.scalar(
        session_query()
        .where(StudySession.status.in_(ACTIVE_SESSION), StudySession.station == station)
        .order_by(StudySession.started_at.desc(), StudySession.id.desc())
        .limit(1)
    )


def active_trial(s: Session, station: str) -> Trial | None:
    """The station's armed or running trial."""
    return s.scalar(
        select(Trial)
        .join(StudySession)
        .where(Trial.status.in_(UNFINISHED_TRIAL), StudySession.station == station)
        .limit(1)
    )
