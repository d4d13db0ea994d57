"""/api/models: the classifier model registry.

    GET    /api/models                      -> ModelsPublic {"data": [model], "count", "active_id"}
    POST   /api/models?name=NAME            body: the model file (application/octet-stream)
                                            -> 201 ModelPublic
    GET    /api/models/{id}                 -> ModelPublic (metrics, header, active)
    GET    /api/models/{id}/file            -> the model file
    POST   /api/models/{id}/activate        body {"reason"} optional -> ModelPublic (arming
                                            now uses it); the gate evaluates it first: 409
                                            below the floor unless a reason is given
    POST   /api/models/deactivate           -> ActiveModel: no active model (the simulation's
                                               truth or rules)
    DELETE /api/models/{id}                 -> 204 (refused while trials reference it)

A bad or foreign file is 422 with the reason the controller would give; a duplicate is 409;
a file over MAX_MODEL_BYTES is 413.
"""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from server import crud
from server.deps import SessionDep, StationDep
from server.errors import Conflict, TooLarge
from server.journal import operator_event
from server.model_gate import evaluate_model, verdict_text
from server.registry import describe
from server.schemas import ActiveModel, Id, ModelActivate, ModelPublic, ModelsPublic

router = APIRouter(prefix="/models", tags=["models"])

MAX_MODEL_BYTES = 16 << 20
"""Largest model file accepted, bytes."""


@router.get("", response_model=ModelsPublic)
def list_models(db: SessionDep) -> ModelsPublic:
    rows = crud.list_models(db)
    active = next((m.id for m in rows if m.active), None)
    data = [ModelPublic.model_validate(describe(m)) for m in rows]
    return ModelsPublic(data=data, count=len(data), active_id=active)


@router.post("", response_model=ModelPublic, status_code=201)
async def upload_model(
    request: Request,
    db: SessionDep,
    name: str | None = Query(default=None, max_length=128),
    notes: str | None = Query(default=None, max_length=2000),
) -> ModelPublic:
    data = await request.body()
    if len(data) > MAX_MODEL_BYTES:
        raise TooLarge(f"model file too large ({len(data)} bytes, at most {MAX_MODEL_BYTES})")
    row = await run_in_threadpool(crud.upload_model, db, data, name=name, notes=notes)
    return ModelPublic.model_validate(describe(row))


@router.post("/deactivate", response_model=ActiveModel)
def deactivate_models(db: SessionDep) -> ActiveModel:
    crud.deactivate_models(db)
    return ActiveModel(active_id=None)


@router.get("/{model_id:int}", response_model=ModelPublic)
def read_model(model_id: Id, db: SessionDep) -> ModelPublic:
    return ModelPublic.model_validate(describe(crud.get_model(db, model_id)))


@router.get("/{model_id:int}/file")
def model_file(model_id: Id, db: SessionDep) -> Response:
    model = crud.get_model(db, model_id)
    return Response(
        model.data,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="model-{model.id}.phm"'},
    )


@router.post("/{model_id:int}/activate", response_model=ModelPublic)
def activate_one(
    model_id: Id, db: SessionDep, station: StationDep, body: ModelActivate | None = None
) -> ModelPublic:
    """The model gate first (server.model_gate): below the floor, or with nothing held out to
    evaluate on, 409 unless the body gives the operator's reason (recorded with the model)."""
    row = crud.get_model(db, model_id)
    settings = station.settings
    evaluation = evaluate_model(settings.database_url, row, floor=settings.model_floor)
    row.evaluation = evaluation
    reason = body.reason if body else None
    if not evaluation["passed"] and not reason:
        db.commit()  # the evaluation is kept: the console shows it with the refusal
        raise Conflict(
            f"model {row.name!r} is below the gate: {verdict_text(evaluation)}. "
            "Activate it anyway only with a reason (recorded with the model)"
        )
    row.activation_reason = None if evaluation["passed"] else reason
    operator_event(
        db,
        "activate model",
        details={"model_id": row.id, "passed": evaluation["passed"], "reason": reason},
    )
    return ModelPublic.model_validate(describe(crud.activate_model(db, model_id)))


@router.delete("/{model_id:int}", status_code=204)
def delete_model(model_id: Id, db: SessionDep) -> Response:
    crud.delete_model(db, model_id)
    return Response(status_code=204)
