"""The controller's fault state: the latched robot, force-sensor and trial-log faults.

One `Fault` at a time (the first stays until it clears). During a trial a fault is a latched
safety stop (ROBOT_FAULT) and ends the trial as faulted; between trials the robot already
holds still, so it is reported and refuses the next arm. A lost robot state or a fault the
robot reported clears by itself once the robot's state is back without one; a force sensor
fault waits for the operator's reset. A trial-log failure faults its trial only (the next
trial gets a new file). A robot watchdog trip between trials (a slow start, a hiccup) is
cleared at once, at most once per second.
"""

from __future__ import annotations

from collections.abc import Callable

from controller.drivers.base import RobotDriver
from controller.loop import ControlLoop
from controller.publisher import Publisher
from controller.wire import EventKind, Fault, RobotFault, SafetyFlag, TrialPhase
from controller.wire.commands import CommandRefused
from controller.wire.faults import robot_fault_label

_WATCHDOG = int(RobotFault.COMMAND_TIMEOUT)  # the plain int, compared every cycle
_ROBOT_FAULT = int(SafetyFlag.ROBOT_FAULT)
_LOG_FAULT = int(SafetyFlag.LOG_FAULT)

Finish = Callable[[TrialPhase, str], None]
"""Ends the running trial in a phase with a reason (and records its phase event)."""


class FaultState:
    """The latched fault (`kind`, `message`) and what raising and clearing it does."""

    def __init__(
        self,
        loop: ControlLoop,
        robot: RobotDriver,
        publisher: Publisher,
        finish: Finish,
        rate_hz: float,
    ) -> None:
        self.loop = loop
        self.robot = robot
        self.publisher = publisher
        self.finish = finish
        self.rate_hz = rate_hz
        self.kind = Fault.NONE
        self.message = ""  # the status document's robot.fault
        self.watchdog_resets = 0
        self._watchdog_cycle = 0

    def latch(self, kind: Fault, detail: str) -> None:
        """Raise a fault (a no-op while one is latched)."""
        if self.kind:
            return
        self.kind, self.message = kind, kind.describe(detail)
        if self.loop.trial_running():
            self.loop.safety.fault(slice(None), SafetyFlag.ROBOT_FAULT, self.message)
            self.finish(TrialPhase.FAULTED, self.message)
        self.publisher.event(EventKind.FAULT, _ROBOT_FAULT, float(kind), self.message)

    def clear(self) -> None:
        self.kind, self.message = Fault.NONE, ""

    def robot_reports(self, fault: int) -> None:
        """This cycle's robot state carried `fault` (a RobotFault code, 0 = none)."""
        if fault:
            loop = self.loop
            if fault == _WATCHDOG and not loop.trial_running() and not loop.safety.latched:
                cycle = self.publisher.cycle
                if self.watchdog_resets == 0 or cycle - self._watchdog_cycle > self.rate_hz:
                    self.robot.request_reset()
                    self.watchdog_resets += 1
                    self._watchdog_cycle = cycle
                    self.publisher.event(
                        EventKind.INFO, fault, text="robot watchdog cleared between trials"
                    )
            elif not self.kind:
                self.latch(Fault.ROBOT_REPORTED, f"{fault} ({robot_fault_label(fault)})")
        elif self.kind and self.kind.clears_with_robot:
            self.clear()  # the link is back or the robot cleared its fault

    def trial_log_failed(self, trial_id: int, why: str, current_trial_id: int) -> None:
        """The trial log could not write trial `trial_id`: its trial (if still running) ends
        faulted; the failure is recorded either way."""
        if trial_id == current_trial_id and self.loop.trial_running():
            self.loop.safety.flags |= _LOG_FAULT
            self.finish(TrialPhase.FAULTED, why)
        self.publisher.event(EventKind.FAULT, _LOG_FAULT, float(Fault.TRIAL_LOG), why)

    def check_reset(self) -> None:
        """Before an operator reset: refused while the robot's state is lost (unless the
        driver reconnects on the reset); a force sensor fault is cleared (it latches again on
        the next failed reading)."""
        if self.kind is Fault.ROBOT_STATE_LOST and not self.robot.reconnects_on_reset:
            raise CommandRefused(f"no robot state ({self.message}); reconnect the robot first")
        if self.kind is Fault.FORCE_SENSOR:
            self.clear()

    def check_ready(self) -> None:
        """Before arming a trial: CommandRefused while a fault is latched."""
        if self.kind:
            raise CommandRefused(f"the robot is not ready: {self.message}")
