"""Fault codes: what a robot reports (`RobotFault`) and what latched the controller (`Fault`).

A robot driver reports its robot's own latched fault in `RobotState.fault` as a `RobotFault`
code (the UDP robot protocol carries these very numbers, docs/robot-protocol.md; a driver for
another robot maps its errors onto them). The controller's fault state holds one `Fault`; its
FAULT events carry that code in `value` and the status document says it in words
(`robot.fault`). Nothing decides on a fault by reading its message.
"""

from __future__ import annotations

from enum import IntEnum


class RobotFault(IntEnum):
    """A robot's own latched fault (`RobotState.fault`), cleared by a reset request."""

    NONE = 0
    COMMAND_TIMEOUT = 1  # the robot's watchdog: no command for its watchdog cycles
    ESTOP = 2  # a command asserted the e-stop
    BAD_COMMAND = 3  # a command carried a non-finite velocity

    @property
    def label(self) -> str:
        """The fault in words ("command timeout")."""
        return self.name.lower().replace("_", " ").replace("estop", "e-stop")


def robot_fault_label(code: int) -> str:
    """The words for a robot fault code, "code N" for one no RobotFault has."""
    try:
        return RobotFault(code).label
    except ValueError:
        return f"code {code}"


class Fault(IntEnum):
    """What latched the controller's fault state (one at a time: the first one stays)."""

    NONE = 0
    ROBOT_STATE_LOST = 1  # no robot state within the timeout, or the link to the robot failed
    ROBOT_REPORTED = 2  # the robot reported a RobotFault
    FORCE_SENSOR = 3  # a force sensor stopped streaming or failed
    TRIAL_LOG = 4  # the durable trial log could not be written (the trial is faulted)

    @property
    def clears_with_robot(self) -> bool:
        """Whether the fault clears by itself once the robot's state is back without a fault
        (a force sensor or the log stay faulted until an operator reset)."""
        return self in (Fault.ROBOT_STATE_LOST, Fault.ROBOT_REPORTED)

    def describe(self, detail: str) -> str:
        """The status document's `robot.fault` text for this fault with its detail."""
        if self is Fault.ROBOT_STATE_LOST:
            return f"robot state stopped arriving: {detail}"
        if self is Fault.ROBOT_REPORTED:
            return f"robot reported fault {detail}"
        if self is Fault.FORCE_SENSOR:
            return f"force sensor: {detail}"
        return detail  # the trial log words its own ("trial log: No space left on device")
