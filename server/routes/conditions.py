"""/api/conditions: the shipped condition library, and validation of inline conditions.

GET  /api/conditions                           -> ConditionsPublic (canonical snapshots)
GET  /api/conditions/{name}                    -> ConditionSnapshot
POST /api/conditions/validate  ConditionSpec   -> ConditionSnapshot, or 422 naming the field
"""

from __future__ import annotations

from fastapi import APIRouter

from controller.conditions import Condition, library, parse_condition
from server.deps import StationDep
from server.errors import NotFound
from server.schemas import ConditionSnapshot, ConditionSpec, ConditionsPublic

router = APIRouter(prefix="/conditions", tags=["conditions"])


def snapshot(condition: Condition) -> ConditionSnapshot:
    return ConditionSnapshot.model_validate(condition.to_dict())


@router.get("", response_model=ConditionsPublic)
def list_conditions() -> ConditionsPublic:
    data = [snapshot(c) for c in library().values()]
    return ConditionsPublic(data=data, count=len(data))


@router.get("/{name}", response_model=ConditionSnapshot)
def read_condition(name: str) -> ConditionSnapshot:
    known = library()
    if name not in known:
        raise NotFound(f"no condition {name!r} in the library ({', '.join(sorted(known))})")
    return snapshot(known[name])


@router.post("/validate", response_model=ConditionSnapshot)
def validate_condition(condition: ConditionSpec, station: StationDep) -> ConditionSnapshot:
    parsed = parse_condition(condition.fields())
    station.settings.safety.check_condition(parsed)  # what a protocol would accept
    return snapshot(parsed)
