"""What the recorder tells the rest of the station, and from which thread.

    class Collect(RecorderListener):
        def on_phase(self, change: PhaseChange) -> None: ...

Reader-thread callbacks must be quick: the prompt page waits behind them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from server.models import TrialStatus


@dataclass(frozen=True)
class PhaseChange:
    """The controller's trial phase changed (seen in a record or an event, whichever first)."""

    trial_id: int
    phase: int
    """The new TrialPhase code."""
    previous: int
    """The phase before (-1: just attached, no earlier phase known)."""
    seq: int
    t_s: float
    """Controller clock of the cycle that changed it, s."""
    event_mono_ns: int | None
    """That cycle on this machine's CLOCK_MONOTONIC (estimated, see ClockMap), ns."""
    detected_mono_ns: int
    """When the reader saw it, CLOCK_MONOTONIC ns."""
    label: int
    """The processed subtask label then (controller.subtask code, -1 unknown)."""
    depth_m: float
    text: str = ""


class RecorderListener:
    """Callbacks of the recorder (no-ops here)."""

    def on_phase(self, change: PhaseChange) -> None:
        """Reader thread, as soon as a phase change is seen."""

    def on_progress(self, live: dict[str, Any]) -> None:
        """Reader thread, after each read that brought records (throttle in the listener);
        `live` is Recorder.live()."""

    def on_controller_event(self, event: dict[str, Any]) -> None:
        """Reader thread, every controller event (server.messages.ControllerEvent's fields)."""

    def on_stream(self, attached: bool) -> None:
        """Reader thread: attached to a (new) controller stream, or detached from one."""

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Writer thread, after a trial's status change was committed."""
