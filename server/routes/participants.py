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

from server import crud
from server.deps import SessionDep
from server.schemas import (
    INT64_MAX,
    Id,
    ParticipantCreate,
    ParticipantPublic,
    ParticipantsPublic,
    ParticipantUpdate,
)

router = APIRouter(prefix="/participants", tags=["participants"])


@router.get("", response_model=ParticipantsPublic)
def list_participants(
    db: SessionDep,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    code: Annotated[str | None, Query(max_length=32, description="code prefix")] = None,
) -> ParticipantsPublic:
    rows, count = crud.list_participants(db, offset=offset, limit=limit, code_prefix=code)
    return ParticipantsPublic(data=[ParticipantPublic.model_validate(p) for p in rows], count=count)


@router.post("", response_model=ParticipantPublic, status_code=201)
def create_participant(body: ParticipantCreate, db: SessionDep) -> ParticipantPublic:
    return ParticipantPublic.model_validate(crud.create_participant(db, body))


@router.get("/{participant_id:int}", response_model=ParticipantPublic)
def read_participant(participant_id: Id, db: SessionDep) -> ParticipantPublic:
    return ParticipantPublic.model_validate(crud.get_participant(db, participant_id))


@router.patch("/{participant_id:int}", response_model=ParticipantPublic)
def update_participant(
    participant_id: Id, body: ParticipantUpdate, db: SessionDep
) -> ParticipantPublic:
    return ParticipantPublic.model_validate(crud.update_participant(db, participant_id, body))


@router.delete("/{participant_id:int}", status_code=204)
def delete_participant(participant_id: Id, db: SessionDep) -> Response:
    crud.delete_participant(db, participant_id)
    return Response(status_code=204)
