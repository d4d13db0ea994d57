"""FastAPI dependencies, as `Annotated` types for route signatures.

    @router.get("/{participant_id}")
    def read(participant_id: int, db: SessionDep, _: OperatorDep) -> ParticipantPublic: ...

- `SessionDep`: a database session for this request (closed afterwards; uncommitted work is
  rolled back, so a failing handler leaves no half-written rows).
- `OperatorDep`: the operator token check (`Authorization: Bearer TOKEN`, constant-time).
- `StationDep`: the app's Station; `SessionServiceDep`, `TrialServiceDep`,
  `ControllerCommandsDep`: its services.
- `ResultsDep`: the protocols' Results (server.results.StudyResults, `app.state.results`).
"""

from __future__ import annotations

import hmac
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from server.controller_commands import ControllerCommands
from server.results import StudyResults
from server.session_service import SessionService
from server.station import Station
from server.trial_service import TrialService

BEARER = "bearer"


def get_station(request: Request) -> Station:
    station: Station = request.app.state.station
    return station


def get_db(station: Annotated[Station, Depends(get_station)]) -> Iterator[Session]:
    with station.sessions() as session:
        yield session


def get_session_service(station: Annotated[Station, Depends(get_station)]) -> SessionService:
    return station.session_service


def get_trial_service(station: Annotated[Station, Depends(get_station)]) -> TrialService:
    return station.trial_service


def get_commands(station: Annotated[Station, Depends(get_station)]) -> ControllerCommands:
    return station.commands


def get_results(request: Request) -> StudyResults:
    results: StudyResults = request.app.state.results
    return results


def token_matches(given: str | None, expected: str) -> bool:
    """Constant-time comparison of a presented token with the operator token."""
    if not given:
        return False
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def require_operator(request: Request) -> None:
    """401 unless the request carries the operator token as a Bearer credential."""
    header = request.headers.get("authorization")
    challenge = {"WWW-Authenticate": 'Bearer realm="phrilab"'}
    if not header:
        raise HTTPException(
            status_code=401,
            detail="operator token required: send 'Authorization: Bearer TOKEN' "
            "(phrilab serve prints the token)",
            headers=challenge,
        )
    scheme, _, credentials = header.partition(" ")
    if scheme.lower() != BEARER or not credentials.strip():
        raise HTTPException(
            status_code=401,
            detail="the Authorization header must be 'Bearer TOKEN'",
            headers=challenge,
        )
    if not token_matches(credentials.strip(), request.app.state.operator_token):
        raise HTTPException(status_code=401, detail="invalid operator token", headers=challenge)


StationDep = Annotated[Station, Depends(get_station)]
SessionDep = Annotated[Session, Depends(get_db)]
SessionServiceDep = Annotated[SessionService, Depends(get_session_service)]
TrialServiceDep = Annotated[TrialService, Depends(get_trial_service)]
ControllerCommandsDep = Annotated[ControllerCommands, Depends(get_commands)]
ResultsDep = Annotated[StudyResults, Depends(get_results)]
OperatorDep = Annotated[None, Depends(require_operator)]
