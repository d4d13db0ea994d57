"""Command handling: validated requests from the channel, applied by the loop between cycles.

The channel thread (`handle`) answers ping and status at once, latches an e-stop at once
(the loop reads the latch every cycle), and does what allocates (loading a model, preparing
an arm's subtask source) before queueing the rest; the loop's thread (`apply_pending`, at
the start of each cycle) applies each queued command and hands its result or refusal back.
A command is dispatched by its type, one method each.
"""

from __future__ import annotations

import hashlib
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from controller import __version__
from controller.conditions import Condition
from controller.config import ControllerConfig
from controller.drivers.base import RobotDriver, RobotState
from controller.errors import InputError, PhrilabError
from controller.fault_state import FaultState, Finish
from controller.loop import ControlLoop
from controller.publisher import Publisher
from controller.sources import OracleSource, RulesSource, SubtaskSource
from controller.tare import Tare
from controller.triallog import TrialLog
from controller.wire import EventKind, SafetyFlag, TrialPhase, safety_words
from controller.wire.commands import (
    AbortRequest,
    ArmRequest,
    Command,
    CommandBusy,
    CommandError,
    CommandInternal,
    CommandInvalid,
    CommandRefused,
    EmptyResult,
    EndRequest,
    EstopRequest,
    LoadModelRequest,
    PingRequest,
    PingResult,
    ResetRequest,
    ShutdownRequest,
    Source,
    StatusRequest,
    TareRequest,
    TareResult,
    TrialResult,
)
from controller.wire.status import ModelInfo

TAKE_TIMEOUT_S = 2.0  # the loop takes a queued command within this, or it is refused busy


@dataclass
class ActiveTrial:
    """What the current (or last) trial runs: the status document reports it."""

    condition: Condition
    source: Source = "oracle"
    model: ModelInfo | None = None


_Prepared = tuple[SubtaskSource, ModelInfo | None, dict[str, Any]]
"""An arm's subtask source, its model and its condition snapshot, made in the channel thread."""


@dataclass
class _Model:
    model: Any  # controller.mlp model, numpy only
    info: ModelInfo


class _Request:
    """A command waiting for the loop to apply it; `prepared` holds what was built for it in
    the channel thread (an arm's subtask source)."""

    __slots__ = ("command", "done", "error", "prepared", "result", "state")

    def __init__(self, command: Command, prepared: Any = None) -> None:
        self.command = command
        self.prepared = prepared
        self.done = threading.Event()
        self.result: msgspec.Struct = EmptyResult()
        self.error: CommandError | None = None
        self.state = "queued"  # -> "taken" by the loop, or "withdrawn" by a busy reply


class CommandHandler:
    """The controller's commands, from the channel to the loop."""

    def __init__(
        self,
        cfg: ControllerConfig,
        loop: ControlLoop,
        robot: RobotDriver,
        faults: FaultState,
        publisher: Publisher,
        trial_log: TrialLog,
        tare: Tare,
        finish: Finish,
        robot_state: Callable[[], RobotState | None],
        status: Callable[[], msgspec.Struct],
        default: Condition,
    ) -> None:
        self.cfg = cfg
        self.loop = loop
        self.robot = robot
        self.faults = faults
        self.publisher = publisher
        self.trial_log = trial_log
        self.tare = tare
        self.finish = finish
        self.robot_state = robot_state
        self.status = status
        self.trial = ActiveTrial(default)
        self.stop = threading.Event()  # set by shutdown
        self._inbox: deque[_Request] = deque()
        self._taking = threading.Lock()  # a request is taken by the loop or withdrawn, never both
        self._models: dict[str, _Model] = {}
        self._apply_by_type: dict[type, Callable[[Any, Any], msgspec.Struct]] = {
            ArmRequest: self._arm,
            AbortRequest: self._abort,
            EndRequest: self._end,
            EstopRequest: self._estop,
            ResetRequest: self._reset,
            TareRequest: self._tare,
            ShutdownRequest: self._shutdown,
        }

    # --- the channel's thread ------------------------------------------------------------

    def handle(self, cmd: Command) -> msgspec.Struct:
        """One validated request -> its result; raises a CommandError subclass to refuse."""
        if isinstance(cmd, PingRequest):
            return PingResult(
                t_s=float(self.publisher.obs.t_s), cycle=self.publisher.cycle, version=__version__
            )
        if isinstance(cmd, StatusRequest):
            return self.status()
        if isinstance(cmd, EstopRequest):
            # Latched here at once, whatever else waits for the loop; the loop then ends the
            # trial and records the event.
            self.loop.safety.estop(slice(None), cmd.reason)
            self.robot.set_estop(True)
        if isinstance(cmd, LoadModelRequest):
            return self._load_model(cmd.path).info
        prepared = None
        if isinstance(cmd, ArmRequest):  # everything that allocates, done here
            try:  # the station's physical bounds, whoever sent the condition
                self.cfg.limits.check_condition(cmd.condition, cmd.target_depth_m)
            except InputError as exc:
                raise CommandInvalid(f"arm command: {exc}") from None
            if cmd.resolved_source == "model":
                assert cmd.model is not None
                self._load_model(cmd.model)
            source, model = self._prepare_source(cmd.resolved_source, cmd.model)
            prepared = (source, model, cmd.condition.to_dict())
        req = _Request(cmd, prepared)
        self._inbox.append(req)
        if not req.done.wait(timeout=TAKE_TIMEOUT_S):
            with self._taking:
                withdrawn = req.state == "queued"
                if withdrawn:  # a refused command must never run later: the loop skips it
                    req.state = "withdrawn"
            if withdrawn:
                raise CommandBusy(
                    f"the control loop did not take the command within {TAKE_TIMEOUT_S:g} s: "
                    "it was not applied"
                )
            req.done.wait()  # the loop took it just now: its answer follows within a cycle
        if req.error is not None:
            raise req.error
        return req.result

    def _load_model(self, path: str) -> _Model:
        from controller.mlp import load_model  # numpy only

        model = load_model(path, rate_hz=self.cfg.rate_hz)
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        self._models[path] = entry = _Model(model, ModelInfo(path=path, sha256=digest))
        return entry

    def _prepare_source(
        self, source: Source, model: str | None
    ) -> tuple[SubtaskSource, ModelInfo | None]:
        """A fresh subtask source for a trial, and what identifies its model."""
        if source == "oracle":
            if not self.robot.has_truth:
                # Ground truth exists only in the simulation: elsewhere it would steer blind.
                raise CommandRefused(
                    "source: 'oracle' is the simulation's ground truth and the robot "
                    f"{self.cfg.robot!r} is not simulated: use 'rules' or a model"
                )
            return OracleSource(1), None
        if source == "rules":
            return RulesSource(1, self.cfg.rate_hz), None
        from controller.mlp import MlpSource

        assert model is not None
        entry = self._models[model]
        return MlpSource(entry.model, 1), entry.info

    # --- the loop's thread ---------------------------------------------------------------

    def apply_pending(self) -> None:
        """Apply every queued command (the loop, between cycles)."""
        while self._inbox:
            req = self._inbox.popleft()
            with self._taking:  # uncontended unless a reply is timing out this very moment
                if req.state == "withdrawn":
                    continue
                req.state = "taken"
            self._apply(req)

    def _apply(self, req: _Request) -> None:
        cmd = req.command
        kind = type(cmd).__struct_config__.tag
        try:
            req.result = self._apply_by_type[type(cmd)](cmd, req.prepared)
            self.publisher.event(EventKind.COMMAND, text=str(kind))
        except CommandError as exc:
            req.error = exc
        except InputError as exc:  # a bad value found deeper down
            req.error = CommandInvalid(str(exc))
        except PhrilabError as exc:
            req.error = CommandRefused(str(exc))
        except Exception as exc:  # a command bug must not stop the loop
            req.error = CommandInternal(f"internal error applying {kind}: {exc!r}")
            self.publisher.event(EventKind.FAULT, text=str(req.error))
        finally:
            req.done.set()

    def _arm(self, cmd: ArmRequest, prepared: _Prepared) -> TrialResult:
        loop = self.loop
        if loop.trial_running():
            raise CommandRefused(
                f"trial {self.publisher.trial_id} is running: end or abort it first"
            )
        latched = int(loop.safety.latched)
        if latched:
            raise CommandRefused(f"safety stop latched ({safety_words(latched)}): reset it first")
        self.faults.check_ready()
        state = self.robot_state()
        if state is None:
            raise CommandRefused("no robot state yet")
        if state.fault:  # a watchdog trip between trials, being cleared: ask again
            raise CommandRefused(f"the robot is not ready: it reports fault {state.fault}")
        source, model, snapshot = prepared
        loop.source = source
        self.trial = ActiveTrial(cmd.condition, cmd.resolved_source, model)
        self.publisher.trial_id = cmd.trial_id
        surface = cmd.surface_m
        self.trial_log.begin(
            cmd.trial_id,
            {
                "kind": "recorded",
                "condition": snapshot,
                "target_depth_m": cmd.target_depth_m,
                "surface_x_m": surface,
                "source": cmd.resolved_source,
                "model": msgspec.to_builtins(model),
                "robot": self.cfg.robot,
                "sensors": self.cfg.sensors,
                "software_version": __version__,
                "bias_n": list(self.tare.bias_n),
                "workpiece_stiffness_npm": cmd.workpiece_stiffness_npm,
            },
        )
        stiffness = cmd.workpiece_stiffness_npm
        loop.start_trials(
            np.array([0]),
            np.array([state.x_m]),
            np.array([np.nan if surface is None else surface]),
            np.array([cmd.target_depth_m]),
            [cmd.condition],
            stiffness_npm=np.array([np.nan if stiffness is None else stiffness]),
        )
        phase = int(loop.phase)
        self.robot.show(phase)  # a simulated participant starts its attempt this cycle
        self.publisher.event(EventKind.PHASE, phase, text="armed")
        return TrialResult(trial_id=cmd.trial_id)

    def _abort(self, cmd: AbortRequest, _: None) -> TrialResult:
        if not self.loop.trial_running():
            raise CommandRefused("no trial is running")
        self.finish(TrialPhase.ABORTED, cmd.reason)
        return TrialResult(trial_id=self.publisher.trial_id)

    def _end(self, cmd: EndRequest, _: None) -> TrialResult:
        if not self.loop.trial_running():
            raise CommandRefused("no trial is running")
        self.finish(TrialPhase.DONE, "ended by the operator")
        return TrialResult(trial_id=self.publisher.trial_id)

    def _estop(self, cmd: EstopRequest, _: None) -> EmptyResult:
        self.loop.safety.estop(slice(None), cmd.reason)
        self.robot.set_estop(True)
        self.finish(TrialPhase.FAULTED, f"e-stop: {cmd.reason}")
        self.publisher.event(EventKind.SAFETY, int(SafetyFlag.ESTOP), text=f"e-stop: {cmd.reason}")
        return EmptyResult()

    def _reset(self, cmd: ResetRequest, _: None) -> EmptyResult:
        self.faults.check_reset()
        self.loop.safety.reset()
        self.robot.set_estop(False)
        self.robot.request_reset()
        self.publisher.event(EventKind.SAFETY, 0, text="reset")
        return EmptyResult()

    def _tare(self, cmd: TareRequest, _: None) -> TareResult:
        if self.loop.trial_running():
            raise CommandRefused("cannot tare during a trial")
        return TareResult(bias_n=self.tare.tare(self.publisher.cycle))

    def _shutdown(self, cmd: ShutdownRequest, _: None) -> EmptyResult:
        self.stop.set()
        return EmptyResult()
