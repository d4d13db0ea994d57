"""/api/conditions: the shipped condition library, and validation of inline conditions.

GET  /api/conditions                 -> ConditionsPublic (canonical snapshots)
GET  /api/conditions/{name}          -> one snapshot
POST /api/conditions/validate  {...} -> the canonical snapshot, or 422 naming the field
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body

from controller.conditions import library, parse_condition
from server.manager import NotFound
from server.schemas import ConditionsPublic

router = APIRouter(prefix="/conditions", tags=["conditions"])


@router.get("", response_model=ConditionsPublic)
def list_conditions() -> ConditionsPublic:
    data = [c.to_dict() for c in library().values()]
    return ConditionsPublic(data=data, count=len(data))


@router.get("/{name}")
def read_condition(name: str) -> dict[str, Any]:
    known = library()
    if name not in known:
        raise NotFound(f"no condition {name!r} in the library ({', '.join(sorted(known))})")
    return known[name].to_dict()


@router.post("/validate")
def validate_condition(condition: Annotated[dict[str, Any], Body()]) -> dict[str, Any]:
    return parse_condition(condition).to_dict()
