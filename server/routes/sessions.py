"""/api/sessions: one participant's run through a protocol.

GET   /api/sessions?status=&participant_id=&protocol_id=   -> SessionsPublic
POST  /api/sessions            SessionCreate  -> 201 SessionDetail (order, pending trials)
GET   /api/sessions/active                    -> SessionDetail of this station's running or
                                                 paused session (404 if none)
GET   /api/sessions/{id}                      -> SessionDetail (with its trials)
PATCH /api/sessions/{id}       SessionUpdate  -> SessionDetail (notes)
POST  /api/sessions/{id}/start | pause | resume | complete   -> SessionDetail
POST  /api/sessions/{id}/abort SessionAbort   -> SessionDetail
GET   /api/sessions/{id}/trials               -> TrialsPublic
GET   /api/sessions/{id}/events?limit=        -> EventsPublic
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import func, select

from server.deps import SessionDep, SessionServiceDep
from server.errors import NotFound
from server.models import Event, SessionStatus, StudySession
from server.schemas import (
    INT64_MAX,
    EventPublic,
    EventsPublic,
    Id,
    SessionAbort,
    SessionCreate,
    SessionDetail,
    SessionsPublic,
    SessionUpdate,
    TrialsPublic,
)
from server.views import latest_attempts, session_public, session_query, trial_public

router = APIRouter(prefix="/sessions", tags=["sessions"])


@router.get("", response_model=SessionsPublic)
def list_sessions(
    db: SessionDep,
    status: SessionStatus | None = None,
    participant_id: Id | None = None,
    protocol_id: Id | None = None,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> SessionsPublic:
    query = session_query()
    if status is not None:
        query = query.where(StudySession.status == status)
    if participant_id is not None:
        query = query.where(StudySession.participant_id == participant_id)
    if protocol_id is not None:
        query = query.where(StudySession.protocol_id == protocol_id)
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(StudySession.id).offset(offset).limit(limit))
    return SessionsPublic(data=[session_public(s) for s in rows], count=count)


@router.post("", response_model=SessionDetail, status_code=201)
def create_session(body: SessionCreate, service: SessionServiceDep) -> SessionDetail:
    return service.create(body)


@router.get("/active", response_model=SessionDetail)
def active_session(service: SessionServiceDep) -> SessionDetail:
    session_id = service.active_session_id()
    if session_id is None:
        raise NotFound("no session is running or paused on this station")
    return service.get(session_id)


@router.get("/{session_id:int}", response_model=SessionDetail)
def read_session(session_id: Id, service: SessionServiceDep) -> SessionDetail:
    return service.get(session_id)


@router.patch("/{session_id:int}", response_model=SessionDetail)
def update_session(
    session_id: Id, body: SessionUpdate, db: SessionDep, service: SessionServiceDep
) -> SessionDetail:
    session = db.get(StudySession, session_id)
    if session is None:
        raise NotFound(f"no session with id {session_id}")
    if "notes" in body.model_fields_set:
        session.notes = body.notes
    db.commit()
    return service.get(session_id)


@router.post("/{session_id:int}/start", response_model=SessionDetail)
async def start_session(session_id: Id, service: SessionServiceDep) -> SessionDetail:
    return await run_in_threadpool(service.start, session_id)


@router.post("/{session_id:int}/pause", response_model=SessionDetail)
async def pause_session(session_id: Id, service: SessionServiceDep) -> SessionDetail:
    return await run_in_threadpool(service.pause, session_id)


@router.post("/{session_id:int}/resume", response_model=SessionDetail)
async def resume_session(session_id: Id, service: SessionServiceDep) -> SessionDetail:
    return await run_in_threadpool(service.resume, session_id)


@router.post("/{session_id:int}/complete", response_model=SessionDetail)
async def complete_session(session_id: Id, service: SessionServiceDep) -> SessionDetail:
    return await run_in_threadpool(service.complete, session_id)


@router.post("/{session_id:int}/abort", response_model=SessionDetail)
async def abort_session(
    session_id: Id, service: SessionServiceDep, body: SessionAbort | None = None
) -> SessionDetail:
    reason = (body or SessionAbort()).reason
    return await run_in_threadpool(service.abort, session_id, reason)


@router.get("/{session_id:int}/trials", response_model=TrialsPublic)
def session_trials(session_id: Id, db: SessionDep) -> TrialsPublic:
    session = db.scalar(session_query().where(StudySession.id == session_id))
    if session is None:
        raise NotFound(f"no session with id {session_id}")
    latest = {t.id for t in latest_attempts(list(session.trials)).values()}
    data = [trial_public(t, t.id in latest) for t in session.trials]
    return TrialsPublic(data=data, count=len(data))


@router.get("/{session_id:int}/events", response_model=EventsPublic)
def session_events(
    session_id: Id,
    db: SessionDep,
    limit: Annotated[int, Query(ge=1, le=10000)] = 1000,
) -> EventsPublic:
    if db.get(StudySession, session_id) is None:
        raise NotFound(f"no session with id {session_id}")
    query = select(Event).where(Event.session_id == session_id)
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(Event.wall_time, Event.id).limit(limit))
    return EventsPublic(data=[EventPublic.model_validate(e) for e in rows], count=count)
