"""/api/participants: pseudonymous participants (codes, never names). Operator token only.

GET    /api/participants?offset=0&limit=100&code=P0   -> ParticipantsPublic
POST   /api/participants        ParticipantCreate     -> 201 ParticipantPublic (409: code taken)
GET    /api/participants/{id}                         -> ParticipantPublic
PATCH  /api/participants/{id}   ParticipantUpdate     -> ParticipantPublic
DELETE /api/participants/{id}                         -> 204 (409 while sessions refer to it)
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from sqlalchemy import func, select

from server.deps import SessionDep
from server.manager import Conflict, NotFound
from server.models import Participant, StudySession
from server.schemas import (
    ParticipantCreate,
    ParticipantPublic,
    ParticipantsPublic,
    ParticipantUpdate,
)

router = APIRouter(prefix="/participants", tags=["participants"])


def _get(db: SessionDep, participant_id: int) -> Participant:
    participant = db.get(Participant, participant_id)
    if participant is None:
        raise NotFound(f"no participant with id {participant_id}")
    return participant


def _code_free(db: SessionDep, code: str, other_than: int | None = None) -> None:
    query = select(Participant.id).where(Participant.code == code)
    if other_than is not None:
        query = query.where(Participant.id != other_than)
    if db.scalar(query) is not None:
        raise Conflict(f"participant code {code!r} is already taken")


@router.get("", response_model=ParticipantsPublic)
def list_participants(
    db: SessionDep,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    code: Annotated[str | None, Query(max_length=32, description="code prefix")] = None,
) -> ParticipantsPublic:
    query = select(Participant)
    if code:
        query = query.where(Participant.code.startswith(code, autoescape=True))
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(Participant.code).offset(offset).limit(limit))
    return ParticipantsPublic(data=[ParticipantPublic.model_validate(p) for p in rows], count=count)


@router.post("", response_model=ParticipantPublic, status_code=201)
def create_participant(body: ParticipantCreate, db: SessionDep) -> ParticipantPublic:
    _code_free(db, body.code)
    participant = Participant(**body.model_dump())
    db.add(participant)
    db.commit()
    return ParticipantPublic.model_validate(participant)


@router.get("/{participant_id}", response_model=ParticipantPublic)
def read_participant(participant_id: int, db: SessionDep) -> ParticipantPublic:
    return ParticipantPublic.model_validate(_get(db, participant_id))


@router.patch("/{participant_id}", response_model=ParticipantPublic)
def update_participant(
    participant_id: int, body: ParticipantUpdate, db: SessionDep
) -> ParticipantPublic:
    participant = _get(db, participant_id)
    changes = body.model_dump(exclude_unset=True)
    if changes.get("code") is None:
        changes.pop("code", None)  # the code can change, never to nothing
    elif changes["code"] != participant.code:
        _code_free(db, changes["code"], other_than=participant_id)
    for key, value in changes.items():
        setattr(participant, key, value)
    db.commit()
    return ParticipantPublic.model_validate(participant)


@router.delete("/{participant_id}", status_code=204)
def delete_participant(participant_id: int, db: SessionDep) -> Response:
    participant = _get(db, participant_id)
    n = db.scalar(select(func.count()).where(StudySession.participant_id == participant_id))
    if n:
        raise Conflict(
            f"participant {participant.code} has {n} session(s): their data is kept, "
            "so the participant cannot be deleted"
        )
    db.delete(participant)
    db.commit()
    return Response(status_code=204)
