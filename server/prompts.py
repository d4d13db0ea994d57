"""What the participant's prompt page shows, and the hubs that push messages to browsers.

    screen = prompt_for(PromptInputs(phase=TrialPhase.CONTACT, depth_m=0.002, ...))
    # {"screen": "progress", "title": "Drill", "detail": "2.0 of 5.0 mm", "progress": 0.4, ...}

Screens, in the order a trial shows them: `waiting` -> `homing` -> `start` (START) ->
`driving` (START gone: Driving was detected) -> `progress` (drill depth toward the target,
during Contact) -> `retract` (RETRACT at the target) -> `rest` (done; next trial soon). Besides:
`stopped` (aborted), `paused`, `fault` (e-stop, robot fault, controller down) and `complete`.
Nothing personal is ever in a prompt (no participant code): only the screen, the depth and
"trial 3 of 12".

`PromptHub` turns the recorder's phase changes and records into prompt messages
(`server.messages.Prompt`) and pushes them the moment they change (progress at most every
`PROGRESS_PERIOD_S`; the bar shows the deepest point reached in this Contact, so drill
vibration never makes it shrink); `BroadcastHub` delivers messages
(`server.messages.ServerMessage`) from any thread to every WebSocket client on the server's
event loop.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any

import numpy as np

from controller.wire import STOPPING_FLAGS, TrialPhase, phase_label
from server.messages import Prompt, ServerMessage, to_json

PROGRESS_PERIOD_S = 0.033
"""Depth updates during Contact at most this often, s (about 30 per second)."""
PROGRESS_STEP = 0.005
"""...and only when the bar moved by at least this fraction of the target."""
LATENCY_WINDOW = 1000
"""Acknowledged prompt updates kept for the latency figures."""


class Screen(StrEnum):
    WAITING = "waiting"
    HOMING = "homing"
    START = "start"
    DRIVING = "driving"
    PROGRESS = "progress"
    RETRACT = "retract"
    REST = "rest"
    STOPPED = "stopped"
    PAUSED = "paused"
    FAULT = "fault"
    COMPLETE = "complete"


class ControllerState(StrEnum):
    UP = "up"
    STARTING = "starting"
    DOWN = "down"  # died or unreachable while it should run


@dataclass(frozen=True)
class PromptInputs:
    """Everything a prompt depends on."""

    controller: ControllerState = ControllerState.STARTING
    phase: int = int(TrialPhase.NONE)
    depth_m: float = 0.0
    target_depth_m: float = 0.005
    label: int = -1
    latched: int = 0
    """Latched safety flags (SafetyFlag bits): an e-stop or a stop shows the fault screen."""
    session_status: str | None = None
    trial_number: int | None = None
    """1-based slot of the current trial, and the slots in the session."""
    n_trials: int | None = None


_ACTIVE = {
    int(TrialPhase.HOMING): (Screen.HOMING, "Get ready", "The robot moves to its start position"),
    int(TrialPhase.ARMED): (Screen.START, "START", ""),
    int(TrialPhase.DRIVING): (Screen.DRIVING, "", "Move the drill to the workpiece"),
    int(TrialPhase.TARGET): (Screen.RETRACT, "RETRACT", "Pull the drill back out"),
    int(TrialPhase.RETRACTED): (Screen.REST, "Well done", "Let go of the handle"),
}


def prompt_for(inputs: PromptInputs) -> dict[str, Any]:
    """The prompt for these inputs: screen, title, detail, progress (0..1 or None)."""
    phase = inputs.phase
    progress: float | None = None
    of = _trial_of(inputs)
    if inputs.controller is ControllerState.DOWN:
        screen, title, detail = Screen.FAULT, "Please wait", "The system is restarting"
    elif inputs.latched & int(STOPPING_FLAGS):
        screen, title, detail = (
            Screen.FAULT,
            "STOP",
            "Let go of the handle. The operator will help you.",
        )
    elif phase == TrialPhase.CONTACT:
        target_mm = inputs.target_depth_m * 1e3
        depth_mm = max(0.0, inputs.depth_m * 1e3)
        progress = min(1.0, depth_mm / target_mm) if target_mm > 0 else 0.0
        screen, title, detail = Screen.PROGRESS, "Drill", f"{depth_mm:.1f} of {target_mm:.1f} mm"
    elif phase in _ACTIVE:
        screen, title, detail = _ACTIVE[phase]
        if phase == TrialPhase.RETRACTED:
            progress = None
    elif inputs.session_status == "paused":
        screen, title, detail = Screen.PAUSED, "Paused", "Take a break"
    elif inputs.session_status == "completed":
        screen, title, detail = Screen.COMPLETE, "Thank you", "The session is complete"
    elif phase == TrialPhase.DONE:
        screen, title = Screen.REST, "Well done"
        detail = f"Trial {of} done. Rest until the next one." if of else "Rest until the next trial"
    elif phase in (TrialPhase.ABORTED, TrialPhase.FAULTED):
        screen, title, detail = Screen.STOPPED, "Trial stopped", "Let go of the handle and wait"
    elif inputs.controller is ControllerState.STARTING:
        screen, title, detail = Screen.WAITING, "Please wait", "The system is starting"
    else:
        screen, title, detail = Screen.WAITING, "Please wait", "The next trial starts soon"
    return {
        "screen": screen.value,
        "title": title,
        "detail": detail,
        "progress": progress,
        "depth_mm": round(max(0.0, inputs.depth_m) * 1e3, 2) if progress is not None else None,
        "target_mm": round(inputs.target_depth_m * 1e3, 2),
        "phase": phase_label(phase),
        "label": inputs.label,
        # The complete screen ends the session: no "Trial 1 of 6" left under "Thank you".
        "trial": (
            {"number": inputs.trial_number, "of": inputs.n_trials}
            if of and screen is not Screen.COMPLETE
            else None
        ),
    }


def _trial_of(inputs: PromptInputs) -> str | None:
    if inputs.trial_number is None or inputs.n_trials is None:
        return None
    return f"{inputs.trial_number} of {inputs.n_trials}"


# ---------------------------------------------------------------------------- hubs


class Subscription:
    """One client's inbox: the newest message only (`latest_only`) or a bounded queue that
    drops its oldest message when full. Used on the event loop only."""

    def __init__(self, latest_only: bool, max_queue: int) -> None:
        self.latest_only = latest_only
        self._items: deque[str] = deque(maxlen=1 if latest_only else max_queue)
        self._ready = asyncio.Event()
        self.dropped = 0

    def put(self, text: str) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(text)
        self._ready.set()

    async def get(self, timeout_s: float | None = None) -> str | None:
        """The next message, or None after timeout_s without one."""
        while not self._items:
            self._ready.clear()
            try:
                await asyncio.wait_for(self._ready.wait(), timeout_s)
            except TimeoutError:
                return None
        return self._items.popleft()


class BroadcastHub:
    """Fan-out of messages to WebSocket clients; `publish` is safe from any thread."""

    def __init__(self, *, latest_only: bool = False, max_queue: int = 2000) -> None:
        self.latest_only = latest_only
        self.max_queue = max_queue
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs: set[Subscription] = set()
        self.published = 0

    def bind(self, loop: asyncio.AbstractEventLoop | None) -> None:
        self._loop = loop

    @property
    def clients(self) -> int:
        return len(self._subs)

    def publish(self, message: ServerMessage) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._deliver(message)
        else:
            try:
                loop.call_soon_threadsafe(self._deliver, message)
            except RuntimeError:  # the loop closed meanwhile (shutdown)
                pass

    def _deliver(self, message: ServerMessage) -> None:
        if isinstance(message, Prompt):  # when the event loop got to it: the latency figures
            message = message.model_copy(update={"published_mono_ns": time.monotonic_ns()})
        text = to_json(message)
        self.published += 1
        for sub in self._subs:
            sub.put(text)

    def subscribe(self, first: ServerMessage | None = None) -> Subscription:
        """A new inbox (event loop only), with `first` already in it."""
        sub = Subscription(self.latest_only, self.max_queue)
        if first is not None:
            sub.put(to_json(first))
        self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.discard(sub)


class PromptHub:
    """The prompt page's state: inputs in (any thread), a message out whenever it changes."""

    def __init__(
        self,
        hub: BroadcastHub | None = None,
        on_screen: Callable[[Prompt], None] | None = None,
    ) -> None:
        self.hub = hub or BroadcastHub(latest_only=True)
        self.mirrors: list[Callable[[Prompt], None]] = []
        """Called with every message too (the operator console's prompt mirror)."""
        self._on_screen = on_screen or (lambda message: None)
        self._lock = threading.Lock()
        self._inputs = PromptInputs()
        self._id = 0
        self._last_progress_at = 0.0
        self._latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._sent: deque[tuple[int, int | None]] = deque(maxlen=256)  # (id, event_mono_ns)
        self._message = Prompt(id=0, **prompt_for(self._inputs), cause="start")

    @property
    def inputs(self) -> PromptInputs:
        return self._inputs

    @property
    def current(self) -> Prompt:
        return self._message

    def update(
        self,
        *,
        cause: str,
        event_mono_ns: int | None = None,
        detected_mono_ns: int | None = None,
        **changes: Any,
    ) -> Prompt | None:
        """Change some inputs; publish and return the message if the prompt changed."""
        with self._lock:
            if "depth_m" in changes:  # the bar shows the deepest point so far: it never shrinks
                phase = changes.get("phase", self._inputs.phase)
                if phase == TrialPhase.CONTACT and self._inputs.phase == TrialPhase.CONTACT:
                    changes["depth_m"] = max(changes["depth_m"], self._inputs.depth_m)
            if changes.get("controller") is ControllerState.DOWN and (
                TrialPhase(changes.get("phase", self._inputs.phase)).running
            ):
                # A controller that died faults its trial: never show its old progress again.
                changes["phase"] = int(TrialPhase.FAULTED)
                changes["depth_m"] = 0.0
            inputs = replace(self._inputs, **changes) if changes else self._inputs
            self._inputs = inputs
            prompt = prompt_for(inputs)
            old = self._message
            old_trial = old.trial.model_dump() if old.trial is not None else None
            same_screen = (old.screen, old.title, old_trial, old.target_mm) == (
                prompt["screen"],
                prompt["title"],
                prompt["trial"],
                prompt["target_mm"],
            )
            if same_screen:
                if prompt["progress"] is None or old.progress is None:
                    if old.detail == prompt["detail"]:
                        return None
                else:
                    now = time.monotonic()
                    moved = abs(prompt["progress"] - old.progress) >= PROGRESS_STEP
                    full = prompt["progress"] >= 1.0 and old.progress < 1.0
                    if not (moved or full) or (
                        now - self._last_progress_at < PROGRESS_PERIOD_S and not full
                    ):
                        return None
            self._id += 1
            self._last_progress_at = time.monotonic()
            message = Prompt(
                id=self._id,
                **prompt,
                cause=cause,
                event_mono_ns=event_mono_ns,
                detected_mono_ns=detected_mono_ns,
                published_mono_ns=time.monotonic_ns(),
            )
            self._message = message
            self._sent.append((self._id, event_mono_ns))
        self.hub.publish(message)
        for mirror in self.mirrors:
            mirror(message)
        if not same_screen:
            self._on_screen(message)
        return message

    def acknowledged(self, message_id: int, received_mono_ns: int) -> float | None:
        """A page applied message `message_id` and said so; its latency (controller event ->
        acknowledgement received), ms, if the message came from a controller event."""
        for sent_id, event_ns in reversed(self._sent):
            if sent_id == message_id:
                if event_ns is None:
                    return None
                latency_ms = (received_mono_ns - event_ns) / 1e6
                self._latencies_ms.append(latency_ms)
                return latency_ms
        return None

    def stats(self) -> dict[str, Any]:
        lat = np.array(self._latencies_ms) if self._latencies_ms else None
        return {
            "clients": self.hub.clients,
            "messages": self._id,
            "current": self._message.model_dump(),
            "ack_latency_ms": None
            if lat is None
            else {
                "n": int(lat.size),
                "p50": round(float(np.percentile(lat, 50)), 3),
                "p99": round(float(np.percentile(lat, 99)), 3),
                "max": round(float(lat.max()), 3),
            },
        }
