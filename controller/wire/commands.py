"""The command channel's messages (server -> controller and back), each one typed.

Newline-delimited JSON over a local (Unix) socket, one request -> one reply:

    request {"id": N, "type": TYPE, ...fields}
    reply   {"id": N, "ok": true, "result": {...}}
            {"id": N, "ok": false, "error": "...", "code": "invalid" | "refused" | ...}

A connection first proves it holds the data dir's key (controller.channel): the controller
sends a `Challenge` with both schema versions, the client answers with an `AuthAnswer` and
gets an `AuthReply`. Both sides refuse a version they do not speak.

Requests are msgspec Structs tagged by "type" (the union `Command`); the controller decodes
every line with `decode_command`, which validates it completely (types, ranges, unknown
fields, the condition through `parse_condition`) before anything reaches the loop, and names
the field of the first problem. Each request type has its result type (`RESULTS`); the status
document is in controller.wire.status. msgspec: validated decoding with field paths,
constraints, unknown fields refused, fast, and no numpy.
"""

from __future__ import annotations

import re
import typing
from enum import StrEnum
from typing import Annotated, Any, Final, Literal, TypeAlias, TypeVar

import msgspec

from controller.conditions import Condition, parse_condition
from controller.errors import InputError, PhrilabError
from controller.wire.status import ControllerStatus, ModelInfo

CHANNEL_VERSION: Final = 2
"""Version of the messages in this module (2: typed replies with error codes). The challenge
carries it as "channel", beside the record layout's SCHEMA_VERSION as "version"."""

MAX_MESSAGE_BYTES: Final = 1 << 20
TARGET_DEPTH_MIN_M: Final = 0.0005
TARGET_DEPTH_MAX_M: Final = 0.05
"""The range of a trial's target depth below the surface, m."""
SURFACE_MIN_M: Final = -1.0
SURFACE_MAX_M: Final = 2.0
"""The range of a calibrated workpiece surface position along X, m (robot frame)."""
STIFFNESS_MIN_NPM: Final = 100.0
STIFFNESS_MAX_NPM: Final = 1e8
"""Registered workpiece contact stiffness range, N/m (a registration outside it is a mistake)."""
REASON_MAX_CHARS: Final = 200
T = TypeVar("T")

Source: TypeAlias = Literal["oracle", "rules", "model"]
SOURCES: Final[tuple[str, ...]] = typing.get_args(Source)


# --- errors --------------------------------------------------------------------------------


class ErrorCode(StrEnum):
    """Why a request failed: the error reply's "code"."""

    INVALID = "invalid"  # the request is malformed or a field is invalid
    REFUSED = "refused"  # valid, but the controller's state does not allow it now
    BUSY = "busy"  # the loop did not take the command in time (stalled or shutting down)
    INTERNAL = "internal"  # a controller bug while handling it
    SCHEMA = "schema"  # the two sides speak different schema versions
    UNAUTHORIZED = "unauthorized"  # the channel key was not proven


class ChannelError(PhrilabError):
    """The controller refused a request or could not be reached (the base of both)."""


class CommandError(ChannelError):
    """The controller answered and said no; `code` says why (one subclass per code)."""

    code: ErrorCode = ErrorCode.INTERNAL


class CommandInvalid(CommandError, InputError):
    """A malformed request or an invalid field (the message names it); `request_id` is the
    request's id when that much of it could be read."""

    code = ErrorCode.INVALID

    def __init__(self, message: str, request_id: int | None = None) -> None:
        super().__init__(message)
        self.request_id = request_id


class CommandRefused(CommandError):
    """A valid request the controller's state does not allow now (a trial runs, a stop is
    latched, the robot is not ready, ...)."""

    code = ErrorCode.REFUSED


class CommandBusy(CommandError):
    """The loop did not take the command in time."""

    code = ErrorCode.BUSY


class CommandInternal(CommandError):
    """The controller failed while handling the request (a bug: see its log)."""

    code = ErrorCode.INTERNAL


COMMAND_ERRORS: Final[dict[ErrorCode, type[CommandError]]] = {
    cls.code: cls for cls in (CommandInvalid, CommandRefused, CommandBusy, CommandInternal)
}


def command_error(code: ErrorCode | None, message: str) -> CommandError:
    """The exception for an error reply's code (CommandError itself for a code it has not)."""
    cls = COMMAND_ERRORS.get(code) if code is not None else None
    return (cls or CommandError)(message)


# --- requests ------------------------------------------------------------------------------


class Request(msgspec.Struct, tag_field="type", forbid_unknown_fields=True):
    """A request; `id` (>= 0) comes back in its reply."""

    id: Annotated[int, msgspec.Meta(ge=0)]


class PingRequest(Request, tag="ping", kw_only=True):
    """-> PingResult."""


class StatusRequest(Request, tag="status", kw_only=True):
    """-> ControllerStatus (controller.wire.status)."""


class ArmRequest(Request, tag="arm", kw_only=True):
    """Start a trial -> TrialResult.

    surface_x_m: the calibrated workpiece surface along X, m; "detect" (or null) to take it
    from the simulated robot or detect it at Contact (a distance schedule needs it given).
    source: the subtask source; default "model" when a model file is given, else "oracle".
    model: path of a classifier model file (.phm), for source "model".
    workpiece_stiffness_npm: the workpiece's registered contact stiffness, N/m: the depth
    estimate takes the elastic compression out with it (controller.depth); null: none.
    """

    trial_id: Annotated[int, msgspec.Meta(gt=0)]
    condition: Condition
    target_depth_m: Annotated[float, msgspec.Meta(ge=TARGET_DEPTH_MIN_M, le=TARGET_DEPTH_MAX_M)]
    surface_x_m: (
        Annotated[float, msgspec.Meta(ge=SURFACE_MIN_M, le=SURFACE_MAX_M)]
        | Literal["detect"]
        | None
    ) = "detect"
    workpiece_stiffness_npm: (
        Annotated[float, msgspec.Meta(ge=STIFFNESS_MIN_NPM, le=STIFFNESS_MAX_NPM)] | None
    ) = None
    source: Source | None = None
    model: str | None = None

    def __post_init__(self) -> None:
        if self.resolved_source == "model" and not self.model:
            raise InputError("source 'model' needs a model file")
        if self.condition.schedule == "distance" and self.surface_m is None:
            raise InputError("a distance schedule needs a calibrated surface_x_m")

    @property
    def surface_m(self) -> float | None:
        """The calibrated surface position, m; None to detect it."""
        surface = self.surface_x_m
        return None if surface is None or surface == "detect" else float(surface)

    @property
    def resolved_source(self) -> Source:
        return self.source or ("model" if self.model else "oracle")


class AbortRequest(Request, tag="abort", kw_only=True):
    """Abort the running trial -> TrialResult."""

    reason: Annotated[str, msgspec.Meta(max_length=REASON_MAX_CHARS)] = "operator"


class EndRequest(Request, tag="end", kw_only=True):
    """End the running trial now (operator): done -> TrialResult."""


class EstopRequest(Request, tag="estop", kw_only=True):
    """Latched emergency stop -> EmptyResult."""

    reason: Annotated[str, msgspec.Meta(max_length=REASON_MAX_CHARS)] = "operator"


class ResetRequest(Request, tag="reset", kw_only=True):
    """Clear the e-stop and latched faults -> EmptyResult."""


class TareRequest(Request, tag="tare", kw_only=True):
    """Zero both force sensors (refused while moving or during a trial) -> TareResult."""


class LoadModelRequest(Request, tag="load_model", kw_only=True):
    """Validate and load a classifier model file -> ModelInfo."""

    path: str


class ShutdownRequest(Request, tag="shutdown", kw_only=True):
    """Safe stop and exit -> EmptyResult."""


Command: TypeAlias = (
    PingRequest
    | StatusRequest
    | ArmRequest
    | AbortRequest
    | EndRequest
    | EstopRequest
    | ResetRequest
    | TareRequest
    | LoadModelRequest
    | ShutdownRequest
)
COMMANDS: Final[dict[str, type[Request]]] = {
    str(cls.__struct_config__.tag): cls for cls in typing.get_args(Command)
}
COMMAND_TYPES: Final[tuple[str, ...]] = tuple(COMMANDS)


# --- results -------------------------------------------------------------------------------


class Result(msgspec.Struct):
    """A request's result (the reply's "result")."""


class EmptyResult(Result):
    pass


class PingResult(Result):
    t_s: float  # controller clock, s
    cycle: int  # loop cycles since start
    version: str  # controller software version


class TrialResult(Result):
    trial_id: int


class TareResult(Result):
    bias_n: tuple[float, float]  # offsets now subtracted from (F_int, F_h), N


RESULTS: Final[dict[str, type[msgspec.Struct]]] = {
    "ping": PingResult,
    "status": ControllerStatus,
    "arm": TrialResult,
    "abort": TrialResult,
    "end": TrialResult,
    "estop": EmptyResult,
    "reset": EmptyResult,
    "tare": TareResult,
    "load_model": ModelInfo,  # the model file loaded: path and sha256
    "shutdown": EmptyResult,
}


# --- replies and the handshake -------------------------------------------------------------


class OkReply(msgspec.Struct, kw_only=True):
    """A request's success: {"id", "ok": true, "result": {...}}."""

    id: int
    ok: Literal[True] = True
    result: msgspec.Struct


class ErrorReply(msgspec.Struct, kw_only=True):
    """A request's failure: {"id", "ok": false, "error", "code"}; id null when the request
    had none that could be read."""

    id: int | None
    ok: Literal[False] = False
    error: str
    code: ErrorCode


class Reply(msgspec.Struct):
    """Either reply as a client reads it; `result` is decoded by the request's type."""

    id: int | None
    ok: bool
    result: msgspec.Raw = msgspec.Raw(b"{}")
    error: str = ""
    code: ErrorCode | None = None


class Challenge(msgspec.Struct, tag_field="type", tag="challenge"):
    """Controller -> client on connect: prove the key (HMAC-SHA256 of the nonce)."""

    nonce: str  # hex
    version: int  # controller.wire.records.SCHEMA_VERSION
    channel: int = 1  # CHANNEL_VERSION (absent: a controller before version 2)


class AuthAnswer(msgspec.Struct):
    """Client -> controller: HMAC-SHA256(key, nonce), hex."""

    hmac: str


class AuthReply(msgspec.Struct, tag_field="type", tag="auth"):
    ok: bool
    error: str = ""
    code: ErrorCode | None = None


# --- coding --------------------------------------------------------------------------------


def _decode_hook(kind: type, obj: Any) -> Any:
    if kind is Condition:
        return parse_condition(obj)
    raise NotImplementedError(f"no decoder for {kind!r}")


def _encode_hook(obj: Any) -> Any:
    if isinstance(obj, Condition):
        return obj.to_dict()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_COMMAND_DECODER: Final = msgspec.json.Decoder(Command, dec_hook=_decode_hook)
_ANY_DECODER: Final = msgspec.json.Decoder()
ENCODER: Final = msgspec.json.Encoder(enc_hook=_encode_hook)
"""JSON for every message here (a Condition as its snapshot, NaN and infinities as null)."""


def encode(msg: msgspec.Struct | dict[str, Any]) -> bytes:
    """One message (a Struct, or a request spelled as a dict) as a JSON line, newline
    included."""
    return ENCODER.encode(msg) + b"\n"


def decode_as(data: bytes, kind: type[T]) -> T:
    """A message of a known type from JSON (a Condition field through `parse_condition`)."""
    return msgspec.json.decode(data, type=kind, dec_hook=_decode_hook)


def decode_command(line: bytes) -> Command:
    """One request line, fully validated; CommandInvalid naming the first problem (its `id`
    attribute holds the request's id when that much could be read)."""
    try:
        return _COMMAND_DECODER.decode(line)
    except msgspec.ValidationError as exc:
        raw = _loose(line)
        raise _invalid(exc, raw) from None
    except msgspec.DecodeError:
        raise CommandInvalid("malformed JSON") from None


def parse_command(raw: Any) -> Command:
    """A request from already-decoded JSON (a dict), validated as `decode_command` does."""
    try:
        cmd: Command = msgspec.convert(raw, Command, dec_hook=_decode_hook)
        return cmd
    except msgspec.ValidationError as exc:
        raise _invalid(exc, raw) from None


def _loose(line: bytes) -> Any:
    try:
        return _ANY_DECODER.decode(line)
    except msgspec.DecodeError:
        return None


def _id_of(raw: Any) -> int | None:
    rid = raw.get("id") if isinstance(raw, dict) else None
    return rid if isinstance(rid, int) and not isinstance(rid, bool) else None


_TYPE_WORDS: Final = {
    "int": "an integer",
    "float": "a number",
    "str": "a string",
    "bool": "a boolean",
    "null": "null",
    "object": "an object",
    "array": "an array",
}
_AT: Final = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_UNKNOWN: Final = re.compile(r"^Object contains unknown field `(?P<name>.*)`$", re.S)
_MISSING: Final = re.compile(r"^Object missing required field `(?P<name>.*)`$", re.S)
_EXPECTED: Final = re.compile(
    r"^Expected `(?P<want>[^`]+)`(?P<rule>[^,]*)(?:, got `(?P<got>[^`]+)`)?$"
)


def _words(types: str) -> str:
    names = [_TYPE_WORDS.get(t.strip(), t.strip()) for t in types.split("|")]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def _invalid(exc: msgspec.ValidationError, raw: Any) -> CommandInvalid:
    """The validation error as one line naming the command and the field."""
    ctype = raw.get("type") if isinstance(raw, dict) else None
    cause = exc.__context__ or exc.__cause__
    match = _AT.match(str(exc))
    assert match is not None
    msg, path = match["msg"], (match["path"] or "").lstrip(".")
    field = path or "the command"
    if not isinstance(raw, dict):
        text = "a command must be a JSON object"
    elif path == "type" or msg == "Object missing required field `type`":
        text = f"unknown command type {ctype!r}" if "type" in raw else "a command needs a type"
    elif isinstance(cause, InputError):
        text = str(cause)  # the condition's own message names its field
    elif (m := _EXPECTED.match(msg)) is not None:
        rule = m["rule"].strip()
        want = _words(m["want"]) + (f" {rule}" if rule else "")
        got = f", got {_words(m['got'])}" if m["got"] else ""
        text = f"{field} must be {want}{got}"
    elif (m := _UNKNOWN.match(msg)) is not None:
        text = f"unknown field {m['name']!r}" + (f" in {path}" if path else "")
    elif (m := _MISSING.match(msg)) is not None:
        text = f"{path + '.' if path else ''}{m['name']} is required"
    elif msg.startswith("Invalid enum value"):
        text = f"{field}: {msg[0].lower()}{msg[1:]}{_choices(ctype, path)}"
    elif msg == "Number out of range":
        text = f"{field} is out of range"
    else:
        text = f"{field}: {msg}" if path else msg
    where = f"{ctype} command: " if isinstance(ctype, str) and ctype in COMMANDS else ""
    if text.startswith("unknown command type") or text.startswith("a command"):
        where = ""
    return CommandInvalid(where + text, _id_of(raw))


def _choices(ctype: Any, path: str) -> str:
    cls = COMMANDS.get(ctype) if isinstance(ctype, str) else None
    if cls is None or "." in path:
        return ""
    for f in msgspec.structs.fields(cls):
        if f.encode_name == path:
            values = [a for t in typing.get_args(f.type) or (f.type,) for a in _literals(t)]
            if values:
                return f" (one of {', '.join(map(str, values))})"
    return ""


def _literals(t: Any) -> list[Any]:
    if typing.get_origin(t) is Literal:
        return list(typing.get_args(t))
    return [a for inner in typing.get_args(t) for a in _literals(inner)]
