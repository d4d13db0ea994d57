"""Create, read, update and delete of the plain resources (participants, classifier models),
one function per action, for the routes. Each takes the request's database session and
commits what it changed; sessions and trials have their services (server.session_service,
server.trial_service), the model registry's validation is server.registry."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.errors import Conflict, NotFound
from server.models import ClassifierModel, Participant, StudySession, Trial
from server.registry import DuplicateModel, activate, deactivate, register_model
from server.schemas import ParticipantCreate, ParticipantUpdate

# ---------------------------------------------------------------------------- participants


def list_participants(
    s: Session, *, offset: int, limit: int, code_prefix: str | None
) -> tuple[list[Participant], int]:
    """A page of participants by code, and how many there are in all."""
    query = select(Participant)
    if code_prefix:
        query = query.where(Participant.code.startswith(code_prefix, autoescape=True))
    count = s.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = list(s.scalars(query.order_by(Participant.code).offset(offset).limit(limit)))
    return rows, count


def get_participant(s: Session, participant_id: int) -> Participant:
    participant = s.get(Participant, participant_id)
    if participant is None:
        raise NotFound(f"no participant with id {participant_id}")
    return participant


def _code_free(s: Session, code: str, other_than: int | None = None) -> None:
    query = select(Participant.id).where(Participant.code == code)
    if other_than is not None:
        query = query.where(Participant.id != other_than)
    if s.scalar(query) is not None:
        raise Conflict(f"participant code {code!r} is already taken")


def create_participant(s: Session, body: ParticipantCreate) -> Participant:
    _code_free(s, body.code)
    participant = Participant(**body.model_dump())
    s.add(participant)
    s.commit()
    return participant


def update_participant(s: Session, participant_id: int, body: ParticipantUpdate) -> Participant:
    participant = get_participant(s, participant_id)
    changes = body.model_dump(exclude_unset=True)
    if changes.get("code") is None:
        changes.pop("code", None)  # the code can change, never to nothing
    elif changes["code"] != participant.code:
        _code_free(s, changes["code"], other_than=participant_id)
    for key, value in changes.items():
        setattr(participant, key, value)
    s.commit()
    return participant


def delete_participant(s: Session, participant_id: int) -> None:
    participant = get_participant(s, participant_id)
    n = s.scalar(select(func.count()).where(StudySession.participant_id == participant_id))
    if n:
        raise Conflict(
            f"participant {participant.code} has {n} session(s): their data is kept, "
            "so the participant cannot be deleted"
        )
    s.delete(participant)
    s.commit()


# ---------------------------------------------------------------------------- models


def list_models(s: Session) -> list[ClassifierModel]:
    return list(s.scalars(select(ClassifierModel).order_by(ClassifierModel.id)))


def get_model(s: Session, model_id: int) -> ClassifierModel:
    model = s.get(ClassifierModel, model_id)
    if model is None:
        raise NotFound(f"no classifier model with id {model_id}")
    return model


def upload_model(
    s: Session, data: bytes, *, name: str | None, notes: str | None
) -> ClassifierModel:
    """Register a model file; InputError for a bad one, Conflict for one registered already."""
    try:
        row = register_model(s, data, name=name, notes=notes)
    except DuplicateModel as exc:
        raise Conflict(str(exc)) from None
    s.commit()
    return row


def activate_model(s: Session, model_id: int) -> ClassifierModel:
    get_model(s, model_id)
    model = activate(s, model_id)
    s.commit()
    s.refresh(model)
    return model


def deactivate_models(s: Session) -> None:
    deactivate(s)
    s.commit()


def delete_model(s: Session, model_id: int) -> None:
    """Refused while trials record the model or it is active."""
    model = get_model(s, model_id)
    used = s.scalar(select(func.count()).select_from(Trial).where(Trial.model_id == model.id))
    if used:
        raise Conflict(f"model {model.id} is recorded in {used} trial(s): it cannot be deleted")
    if model.active:
        raise Conflict(f"model {model.id} is active: activate another or deactivate first")
    s.delete(model)
    s.commit()
