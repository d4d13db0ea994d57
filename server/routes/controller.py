"""/api/controller: the controller process as the console sees it, and its commands.

    GET  /api/health                        -> {"status": "ok", ...}  (no token: a liveness probe)
    GET  /api/controller                    -> ControllerPublic (supervisor, status, live, ...)
    POST /api/controller/estop  EstopBody?  -> CommandResult (latched stop; a running trial faults)
    POST /api/controller/reset              -> CommandResult (clear the e-stop and latched faults)
    POST /api/controller/tare               -> CommandResult (409 while moving or in a trial)
    POST /api/controller/restart            -> ControllerPublic (safe stop, then a new process)

503 when the controller cannot be reached, 409 with its reason when it refuses.
"""

from __future__ import annotations

from fastapi import APIRouter

from controller import __version__
from server.deps import ControllerCommandsDep, StationDep
from server.errors import Conflict
from server.schemas import CommandResult, ControllerPublic, EstopBody, HealthPublic
from server.supervisor import SupervisorState

public_router = APIRouter(tags=["health"])
router = APIRouter(prefix="/controller", tags=["controller"])


@public_router.get("/health", response_model=HealthPublic)
def health(station: StationDep) -> HealthPublic:
    sup = station.supervisor
    return HealthPublic(
        status="ok",
        version=__version__,
        controller=(sup.state if sup is not None else SupervisorState.DISABLED).value,
        recorder_attached=station.recorder.attached,
    )


@router.get("", response_model=ControllerPublic)
def controller_state(station: StationDep) -> ControllerPublic:
    return ControllerPublic.model_validate(station.controller_state())


@router.post("/estop", response_model=CommandResult)
def estop(commands: ControllerCommandsDep, body: EstopBody | None = None) -> CommandResult:
    reason = (body or EstopBody()).reason
    return CommandResult(command="estop", result=commands.run("estop", reason=reason))


@router.post("/reset", response_model=CommandResult)
def reset(commands: ControllerCommandsDep) -> CommandResult:
    return CommandResult(command="reset", result=commands.run("reset"))


@router.post("/tare", response_model=CommandResult)
def tare(commands: ControllerCommandsDep) -> CommandResult:
    return CommandResult(command="tare", result=commands.run("tare"))


@router.post("/restart", response_model=ControllerPublic)
def restart(station: StationDep) -> ControllerPublic:
    sup = station.supervisor
    if sup is None:
        raise Conflict("this server does not manage a controller process")
    if station.recorder.open_trials:
        raise Conflict("a trial is armed or running: end or abort it before a restart")
    sup.restart_controller()
    sup.wait_ready(15.0)
    return ControllerPublic.model_validate(station.controller_state())
