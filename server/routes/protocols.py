"""/api/protocols: study designs (conditions, repetitions, order policy, seed, target depth).

    GET    /api/protocols                                     -> ProtocolsPublic
    POST   /api/protocols          ProtocolCreate             -> 201 ProtocolPublic
    GET    /api/protocols/{id}                                -> ProtocolPublic
    PATCH  /api/protocols/{id}     ProtocolUpdate             -> ProtocolPublic (409: locked)
    DELETE /api/protocols/{id}                                -> 204 (409 once a session uses it)
    GET    /api/protocols/{id}/preview?participant_code=P01   -> OrderPreview (nothing stored)

Conditions are library names ("C2") or inline conditions; either way the protocol stores the
full, validated snapshot. A protocol is locked once a session uses it.
"""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from sqlalchemy import func, select

from controller.conditions import library, parse_condition
from controller.errors import InputError
from controller.safety import SafetyLimits
from server.deps import SessionDep, StationDep
from server.errors import Conflict, NotFound
from server.models import PROTOCOL_DESIGN_FIELDS, Protocol, StudySession, completed_participants
from server.orders import OrderPolicy, make_order
from server.schemas import (
    INT64_MAX,
    ConditionSpec,
    Id,
    OrderPreview,
    ProtocolCreate,
    ProtocolPublic,
    ProtocolsPublic,
    ProtocolUpdate,
)

router = APIRouter(prefix="/protocols", tags=["protocols"])


def condition_snapshots(
    items: Sequence[str | ConditionSpec], limits: SafetyLimits | None = None
) -> list[dict[str, Any]]:
    """Full snapshots of library names and inline conditions, each within the station's
    physical bounds (`limits`, its safety settings); InputError naming the item."""
    known = library()
    limits = limits or SafetyLimits()
    out: list[dict[str, Any]] = []
    for i, item in enumerate(items):
        if isinstance(item, str):
            name = item.strip()
            if name not in known:
                raise InputError(
                    f"conditions[{i}]: unknown condition {name!r} "
                    f"(library: {', '.join(sorted(known))})"
                )
            condition = known[name]
        else:
            try:
                condition = parse_condition(item.fields(), where=f"conditions[{i}]")
            except InputError as exc:
                text = str(exc)
                raise InputError(
                    text if text.startswith("conditions[") else f"conditions[{i}]: {text}"
                ) from None
        limits.check_condition(condition, where=f"conditions[{i}]")
        out.append(condition.to_dict())
    names = [c["name"] for c in out]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(f"conditions: duplicate condition name(s) {', '.join(duplicates)}")
    return out


def check_depth(target_depth_m: float, limits: SafetyLimits) -> None:
    """InputError unless the target depth lies within the station's bounds."""
    low, high = limits.depth_min_m, limits.depth_max_m
    if not low <= target_depth_m <= high:
        raise InputError(
            f"target_depth_m: {target_depth_m:g} m is outside the station's bounds "
            f"{low:g} .. {high:g} m (safety settings)"
        )


def protocol_public(protocol: Protocol) -> ProtocolPublic:
    return ProtocolPublic.model_validate(
        {
            **{c.key: getattr(protocol, c.key) for c in Protocol.__table__.columns},
            "n_slots": len(protocol.conditions) * protocol.repetitions,
        }
    )


def _get(db: SessionDep, protocol_id: Id) -> Protocol:
    protocol = db.get(Protocol, protocol_id)
    if protocol is None:
        raise NotFound(f"no protocol with id {protocol_id}")
    return protocol


def _name_free(db: SessionDep, name: str, other_than: int | None = None) -> None:
    query = select(Protocol.id).where(Protocol.name == name)
    if other_than is not None:
        query = query.where(Protocol.id != other_than)
    if db.scalar(query) is not None:
        raise Conflict(f"a protocol named {name!r} already exists")


@router.get("", response_model=ProtocolsPublic)
def list_protocols(
    db: SessionDep,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> ProtocolsPublic:
    count = db.scalar(select(func.count()).select_from(Protocol)) or 0
    rows = db.scalars(select(Protocol).order_by(Protocol.id).offset(offset).limit(limit))
    return ProtocolsPublic(data=[protocol_public(p) for p in rows], count=count)


@router.post("", response_model=ProtocolPublic, status_code=201)
def create_protocol(body: ProtocolCreate, db: SessionDep, station: StationDep) -> ProtocolPublic:
    limits = station.settings.safety
    conditions = condition_snapshots(body.conditions, limits)
    check_depth(body.target_depth_m, limits)
    _name_free(db, body.name)
    protocol = Protocol(
        name=body.name,
        description=body.description,
        conditions=conditions,
        repetitions=body.repetitions,
        order_policy=body.order_policy,
        seed=secrets.randbelow(2**32) if body.seed is None else body.seed,
        target_depth_m=body.target_depth_m,
        requeue=body.requeue,
    )
    db.add(protocol)
    db.commit()
    return protocol_public(protocol)


@router.get("/{protocol_id:int}", response_model=ProtocolPublic)
def read_protocol(protocol_id: Id, db: SessionDep) -> ProtocolPublic:
    return protocol_public(_get(db, protocol_id))


@router.patch("/{protocol_id:int}", response_model=ProtocolPublic)
def update_protocol(
    protocol_id: Id, body: ProtocolUpdate, db: SessionDep, station: StationDep
) -> ProtocolPublic:
    protocol = _get(db, protocol_id)
    limits = station.settings.safety
    changes = {k: v for k, v in body.model_dump(exclude_unset=True).items() if v is not None}
    design = [f for f in PROTOCOL_DESIGN_FIELDS if f in changes]
    if protocol.locked and design:
        raise Conflict(
            f"protocol {protocol.name!r} is locked (a session uses it): cannot change "
            f"{', '.join(design)}; create a new protocol instead"
        )
    if body.conditions is not None:
        changes["conditions"] = condition_snapshots(body.conditions, limits)
    if body.target_depth_m is not None:
        check_depth(body.target_depth_m, limits)
    if "name" in changes and changes["name"] != protocol.name:
        _name_free(db, changes["name"], other_than=protocol_id)
    for key, value in changes.items():
        setattr(protocol, key, value)
    db.commit()
    return protocol_public(protocol)


@router.delete("/{protocol_id:int}", status_code=204)
def delete_protocol(protocol_id: Id, db: SessionDep) -> Response:
    protocol = _get(db, protocol_id)
    n = db.scalar(select(func.count()).where(StudySession.protocol_id == protocol_id))
    if n or protocol.locked:
        raise Conflict(f"protocol {protocol.name!r} is used by {n} session(s): it is kept")
    db.delete(protocol)
    db.commit()
    return Response(status_code=204)


@router.get("/{protocol_id:int}/preview", response_model=OrderPreview)
def preview_order(
    protocol_id: Id,
    db: SessionDep,
    participant_code: Annotated[str | None, Query(min_length=1, max_length=32)] = None,
    simulated: bool = False,
    order_policy: OrderPolicy | None = None,
) -> OrderPreview:
    """The order a session would get; `order_policy` previews a policy not saved yet."""
    protocol = _get(db, protocol_id)
    try:
        order = make_order(
            protocol.condition_names,
            protocol.repetitions,
            order_policy or protocol.order_policy,
            protocol.seed,
            participant_code=participant_code,
            completed_participants=completed_participants(db, protocol.id, simulated=simulated),
        )
    except InputError as exc:
        raise InputError(
            f"participant_code: {exc}" if participant_code is None else str(exc)
        ) from None
    return OrderPreview(
        protocol_id=protocol.id,
        participant_code=participant_code,
        conditions_by_slot=list(order.conditions_by_slot),
        provenance=order.provenance(),
    )
