"""The WebSocket messages between the server and the browser: one pydantic model each.

    /ws/prompt                  the participant's prompt page (no token; nothing personal)
        server -> page          Prompt (the current one first, then every change), Ping when idle
        page -> server          Ack (the page applied a prompt: the latency figures), Ping -> Pong
    /ws/operator?token=TOKEN    the operator console (or a first Auth within 5 s)
        server -> console       Hello first (with a State), then State 10 times a second,
                                ControllerEventMessage, PhaseMessage, PromptMirror,
                                TrialMessage, SessionMessage, ControllerStarted/-Exited;
                                Ping when idle; a bad or missing token: ErrorMessage, then
                                close 4401
        console -> server       Auth, Ping -> Pong

Every message is a JSON object whose `type` names it (the `type` field's one value). Units:
`*_mono_ns` are this machine's CLOCK_MONOTONIC, ns (the clock of the latency figures); `t_s` is
the controller's clock, s; `wall_time` is ISO 8601 UTC; depths are m unless the name says mm.
ui/generated/wire.js carries every `type` for the browser (`python -m server.ui_constants`).
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Final, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from server.schemas import SessionPublic, TrialPublic

CLOSE_UNAUTHORIZED: Final = 4401
"""WebSocket close code of a bad or missing operator token."""


class ServerMessage(BaseModel):
    """A message the server sends."""

    model_config = ConfigDict(extra="forbid")


class ClientMessage(BaseModel):
    """A message a browser sends (unknown fields are ignored, like unknown messages)."""

    model_config = ConfigDict(extra="ignore")


# ---------------------------------------------------------------------------- both sockets


class Ping(ServerMessage):
    """server -> browser when the socket was idle for 2 s (the browser reconnects after 3
    silent periods)."""

    type: Literal["ping"] = "ping"
    mono_ns: int
    """When it was sent, CLOCK_MONOTONIC ns."""


class Pong(ServerMessage):
    """server -> browser: the answer to a PingRequest."""

    type: Literal["pong"] = "pong"
    mono_ns: int
    """When it was sent, CLOCK_MONOTONIC ns (the browser's clock sync)."""


class PingRequest(ClientMessage):
    """browser -> server: answer with a Pong."""

    type: Literal["ping"]


# ---------------------------------------------------------------------------- /ws/prompt


class TrialOf(BaseModel):
    """`number` (1-based slot) of `of` slots in the session."""

    number: int | None
    of: int | None


class Prompt(ServerMessage):
    """server -> prompt page: what the page shows now (server.prompts.prompt_for). Also
    mirrored to the console (PromptMirror) and part of every State."""

    type: Literal["prompt"] = "prompt"
    id: int
    """Increases with every change; the page acknowledges it (Ack)."""
    screen: str
    """A server.prompts.Screen value: waiting, homing, start, driving, progress, ..."""
    title: str
    detail: str
    progress: float | None
    """Depth over target, 0..1, during Contact (else None: no bar)."""
    depth_mm: float | None
    """Deepest point so far, mm (with progress only)."""
    target_mm: float
    phase: str | None
    """The controller's TrialPhase label ("contact")."""
    label: int
    """Processed subtask code (controller.subtask; -1 unknown)."""
    trial: TrialOf | None
    cause: str
    """What changed the prompt: start, phase, progress, arm, session, controller, restore."""
    event_mono_ns: int | None = None
    """The controller cycle that caused it, CLOCK_MONOTONIC ns (None: not a controller event)."""
    detected_mono_ns: int | None = None
    """When the server saw that cycle, CLOCK_MONOTONIC ns."""
    published_mono_ns: int | None = None
    """When the event loop sent it, CLOCK_MONOTONIC ns (stamped at delivery)."""


class Ack(ClientMessage):
    """prompt page -> server: the page applied prompt `id` (its latency is measured)."""

    type: Literal["ack"]
    id: int


# ---------------------------------------------------------------------------- /ws/operator


class Auth(ClientMessage):
    """console -> server, first message when the URL has no token (within 5 s)."""

    type: Literal["auth"]
    token: str | None = None


class ErrorMessage(ServerMessage):
    """server -> console: the token is missing or wrong; the socket closes with 4401 next."""

    type: Literal["error"] = "error"
    detail: str


class ControllerView(BaseModel):
    supervisor: dict[str, Any]
    """The process: state, pid, restarts, last exit, log file (Supervisor.info())."""
    reachable: bool
    """The stream is attached and its writer is alive."""
    status: dict[str, Any] | None
    """The controller's own status document (NaN as null)."""


class LiveViewLink(BaseModel):
    url: str


class Storage(BaseModel):
    """Whether the database takes the recorder's writes (the console's Storage pill)."""

    ok: bool
    since: str | None = None
    """When writes began to fail (ISO 8601 UTC)."""
    error: str | None = None
    """The newest database error."""
    failures: int = 0
    """Failed attempts since the last write that went through."""
    waiting_records: int = 0
    """Samples held in memory until the database takes them."""
    waiting_events: int = 0
    waiting_items: int = 0
    """Trial starts and finishes to apply again."""


class State(ServerMessage):
    """server -> console, 10 times a second while a console is connected."""

    type: Literal["state"] = "state"
    wall_time: str
    mono_ns: int
    """When it was built, CLOCK_MONOTONIC ns."""
    controller: ControllerView
    live: dict[str, Any]
    """The newest record (units in its names: x_m, v_mps, f_h_n, ...) and stream state."""
    session: dict[str, Any] | None
    """The station's running or paused session (SessionPublic), if any."""
    trial: dict[str, Any] | None
    """The armed or running trial (TrialPublic), if any."""
    prompt: Prompt
    """What the prompt page shows now."""
    prompt_clients: int = 0
    """Prompt pages connected now (0: the participant sees nothing; arming asks first)."""
    recorder: dict[str, Any]
    """The recorder's counters (Recorder.stats())."""
    liveview: LiveViewLink | None
    """The live view's address, when it runs."""
    storage: Storage = Storage(ok=True)
    """Whether the recorder's database writes go through (a storage fault strands nothing:
    what waits is written once the database takes it)."""


class Hello(ServerMessage):
    """server -> console, first after a good token."""

    type: Literal["hello"] = "hello"
    version: str
    state: State


class ControllerEvent(BaseModel):
    """One controller event as it happens (also stored in the events table)."""

    trial_id: int | None
    """The trial it belongs to (None: outside any trial)."""
    session_id: int | None
    seq: int
    """Loop cycle it happened in."""
    t_s: float
    """Controller clock, s."""
    code: int
    """Kind-specific: the new TrialPhase, the SafetyFlag bits, the subtask code."""
    value: float | None
    """Kind-specific number (depth at a phase change, m; force at a limit, N)."""
    text: str
    details: dict[str, Any] | None = None
    kind: str
    """The stored kind (server.models.EventKind: phase, safety, fault, ...)."""
    wire_kind: str
    """The controller's kind (controller.wire.EventKind, lower case)."""
    controller_trial_id: int
    wall_time: str
    event_mono_ns: int | None
    """Its cycle on CLOCK_MONOTONIC, ns (None before the clock map has a record)."""
    detected_mono_ns: int
    """When the recorder read it, CLOCK_MONOTONIC ns."""


class ControllerEventMessage(ServerMessage):
    """server -> console: every controller event."""

    type: Literal["event"] = "event"
    event: ControllerEvent


class PhaseMessage(ServerMessage):
    """server -> console: the controller's trial phase changed."""

    type: Literal["phase"] = "phase"
    trial_id: int
    phase: str
    """The new phase's label ("contact"; the code as text for an unknown one)."""
    previous: int
    """The phase code before (-1: the recorder just attached)."""
    seq: int
    t_s: float
    """Controller clock of the cycle that changed it, s."""
    text: str
    """The phase event's text ("done: retracted 6.0 mm"), or "" when a record showed it."""


class PromptMirror(ServerMessage):
    """server -> console: every prompt the page is sent."""

    type: Literal["prompt"] = "prompt"
    prompt: Prompt


class TrialMessage(ServerMessage):
    """server -> console: a trial changed (armed, running, finished, edited)."""

    type: Literal["trial"] = "trial"
    trial: TrialPublic


class SessionMessage(ServerMessage):
    """server -> console: a session changed."""

    type: Literal["session"] = "session"
    session: SessionPublic


class ControllerStarted(ServerMessage):
    """server -> console: the supervised controller process started."""

    type: Literal["controller"] = "controller"
    state: Literal["running"] = "running"
    pid: int


class ControllerExited(ServerMessage):
    """server -> console: the supervised controller process exited (it is restarted)."""

    type: Literal["controller"] = "controller"
    state: Literal["exited"] = "exited"
    reason: str


SERVER_MESSAGES: Final[tuple[type[ServerMessage], ...]] = (
    Ping,
    Pong,
    Prompt,
    ErrorMessage,
    State,
    Hello,
    ControllerEventMessage,
    PhaseMessage,
    PromptMirror,
    TrialMessage,
    SessionMessage,
    ControllerStarted,
    ControllerExited,
)
CLIENT_MESSAGES: Final[tuple[type[ClientMessage], ...]] = (PingRequest, Ack, Auth)

PromptPageMessage = Annotated[PingRequest | Ack, Field(discriminator="type")]
ConsoleMessage = Annotated[PingRequest | Auth, Field(discriminator="type")]
_PROMPT_PAGE: TypeAdapter[PingRequest | Ack] = TypeAdapter(PromptPageMessage)
_CONSOLE: TypeAdapter[PingRequest | Auth] = TypeAdapter(ConsoleMessage)


def message_type(model: type[BaseModel]) -> str:
    """The `type` value of a message model (its `type` field's one literal)."""
    (value,) = get_args(model.model_fields["type"].annotation)
    return str(value)


def from_prompt_page(text: str) -> PingRequest | Ack | None:
    """A prompt page's message, None for anything else (ignored, never an error)."""
    return _parse(_PROMPT_PAGE, text)


def from_console(text: str) -> PingRequest | Auth | None:
    """A console's message, None for anything else (ignored, never an error)."""
    return _parse(_CONSOLE, text)


def _parse(adapter: TypeAdapter[Any], text: str) -> Any:
    try:
        return adapter.validate_json(text)
    except (ValidationError, ValueError):
        return None


def to_json(message: ServerMessage) -> str:
    """The message as JSON text (numpy numbers as plain ones; NaN is refused)."""
    data = message.model_dump(mode="json", fallback=_json_default)
    return json.dumps(data, allow_nan=False)


def _json_default(value: Any) -> Any:
    item = getattr(value, "item", None)  # numpy scalars
    if callable(item):
        return item()
    if hasattr(value, "isoformat"):
        return value.isoformat()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def json_safe(value: Any) -> Any:
    """`value` with NaN and infinities as None (JSON has neither; the controller's status
    document may hold them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
