"""What the recorder's observations do to the rest of the station: phase changes and depth
go to the prompt page, controller events and phases to the operator console, trial status
changes to the trial service.

    listener = StationListener(prompts, console_hub, on_trial_update=trials.on_trial_update,
                               mono_ns=clock.mono_ns, supervised=True)
    recorder = Recorder(sessionmaker, data_dir, listener=listener)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from controller.wire import STOPPING_FLAGS, TrialPhase, phase_label
from server.messages import ControllerEvent, ControllerEventMessage, PhaseMessage
from server.models import TrialStatus
from server.prompts import BroadcastHub, ControllerState, PromptHub
from server.recorder import PhaseChange, RecorderListener

log = logging.getLogger("phrilab.server")


class StationListener(RecorderListener):
    """The recorder's listener in a running station.

    on_trial_update: the trial service's (writer thread; an exception is logged, the writer
    goes on). mono_ns: controller time, s -> CLOCK_MONOTONIC, ns (the recorder's clock map).
    supervised: a supervisor reports the controller's state; without one, the stream does.
    """

    def __init__(
        self,
        prompts: PromptHub,
        console: BroadcastHub,
        *,
        on_trial_update: Callable[[int, TrialStatus, str], None],
        mono_ns: Callable[[float], int | None],
        supervised: bool,
    ) -> None:
        self.prompts = prompts
        self.console = console
        self.trial_update = on_trial_update
        self.mono_ns = mono_ns
        self.supervised = supervised

    def on_phase(self, change: PhaseChange) -> None:
        self.prompts.update(
            cause="phase",
            event_mono_ns=change.event_mono_ns,
            detected_mono_ns=change.detected_mono_ns,
            phase=change.phase,
            label=change.label,
            depth_m=change.depth_m,
        )
        self.console.publish(
            PhaseMessage(
                trial_id=change.trial_id,
                phase=phase_label(change.phase) or str(change.phase),
                previous=change.previous,
                seq=change.seq,
                t_s=change.t_s,
                text=change.text,
            )
        )

    def on_progress(self, live: dict[str, Any]) -> None:
        latched = int(live.get("safety_flags", 0)) & int(STOPPING_FLAGS)
        inputs = self.prompts.inputs
        in_material = live["phase_code"] == TrialPhase.CONTACT
        if not (in_material or latched != inputs.latched or live["label"] != inputs.label):
            return
        t_s = live.get("t_s")
        self.prompts.update(
            cause="progress",
            event_mono_ns=self.mono_ns(t_s) if t_s is not None else None,
            detected_mono_ns=time.monotonic_ns(),
            depth_m=live.get("depth_m") or 0.0,
            label=live["label"],
            latched=latched,
        )

    def on_controller_event(self, event: dict[str, Any]) -> None:
        try:
            message = ControllerEventMessage(event=ControllerEvent(**event))
        except ValueError:  # a malformed event must not cost the reader its records
            log.exception("controller event %r", event)
            return
        self.console.publish(message)

    def on_stream(self, attached: bool) -> None:
        if not self.supervised:
            state = ControllerState.UP if attached else ControllerState.DOWN
            self.prompts.update(cause="controller", controller=state)

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        try:
            self.trial_update(trial_id, status, reason)
        except Exception:  # the recorder's writer must go on
            log.exception("trial %d update", trial_id)
