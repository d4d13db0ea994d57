"""The browser's constants, generated from their Python definitions into one ES module,
ui/generated/wire.js, which the console and the prompt page import (never hand copies).

    phrilab gen-ui            # write ui/generated/wire.js
    phrilab gen-ui --check    # exit 1 when the file is stale

Covered: trial phases (controller.wire.TrialPhase: labels by code, the running, active and
finished ones), safety flags (SafetyFlag bits, the stopping ones, the console's name of
each), subtasks (controller.subtask), event kinds (stored and on the wire), trial and session
statuses (server.models), the Results' states (server.schemas), supervisor states, and
every WebSocket message type (server.messages). tests/test_ui_constants.py fails when the
file is stale.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from enum import Enum
from pathlib import Path
from typing import Any, Final

from controller import subtask
from controller.wire import SAFETY_WORDS, STOPPING_FLAGS, EventKind, SafetyFlag, TrialPhase
from server.messages import (
    CLIENT_MESSAGES,
    CLOSE_UNAUTHORIZED,
    SERVER_MESSAGES,
    ControllerExited,
    ControllerStarted,
    message_type,
)
from server.models import UNFINISHED_TRIAL, SessionStatus, TrialStatus
from server.models import EventKind as StoredEventKind
from server.schemas import ResultsState
from server.supervisor import SupervisorState

OUTPUT: Final = Path(__file__).resolve().parent.parent / "ui" / "generated" / "wire.js"
COMMAND: Final = "phrilab gen-ui"

SAFETY_TEXT: Final[Mapping[SafetyFlag, str]] = SAFETY_WORDS
"""What the console calls each safety flag (every flag but NONE must have one)."""


def _flags() -> list[SafetyFlag]:
    return [f for f in SafetyFlag if f.value and f.value & (f.value - 1) == 0]


def _labels(phases: Iterable[TrialPhase]) -> list[str]:
    return [p.label for p in phases]


def _by_name(members: Iterable[Enum]) -> dict[str, Any]:
    return {m.name: m.value for m in members}


def constants() -> dict[str, tuple[str, Any]]:
    """Every constant: name -> (what it is, its JSON value). Raises ValueError when a Python
    definition has no browser counterpart yet (a safety flag without a name)."""
    phases = sorted(TrialPhase, key=int)
    if [int(p) for p in phases] != list(range(len(phases))):
        raise ValueError("TrialPhase codes must be 0, 1, 2, ... for PHASES to index them")
    missing = [f.name for f in _flags() if f not in SAFETY_TEXT]
    if missing:
        raise ValueError(f"SAFETY_TEXT has no name for {', '.join(str(m) for m in missing)}")
    types = [message_type(m) for m in (*SERVER_MESSAGES, *CLIENT_MESSAGES)]
    return {
        "PHASES": ("TrialPhase labels, index = code (controller.wire)", _labels(phases)),
        "PHASE": ("TrialPhase codes by name", _by_name(phases)),
        "RUNNING_PHASES": (
            "a trial is under way (homing included): TrialPhase.running",
            _labels(p for p in phases if p.running),
        ),
        "ACTIVE_PHASES": (
            "the participant drives the robot: TrialPhase.active",
            _labels(p for p in phases if p.active),
        ),
        "FINISHED_PHASES": ("TrialPhase.finished", _labels(p for p in phases if p.finished)),
        "SAFETY_FLAGS": ("SafetyFlag bits by name (a record's safety_flags)", _by_name(_flags())),
        "SAFETY_NAMES": (
            "what the console calls each SafetyFlag bit",
            {str(int(f)): SAFETY_TEXT[f] for f in _flags()},
        ),
        "STOPPING_FLAGS": ("bits that force v_ref to zero", int(STOPPING_FLAGS)),
        "ESTOP_BIT": ("the latched emergency stop's bit", int(SafetyFlag.ESTOP)),
        "SUBTASKS": ("subtask names, index = code (controller.subtask)", list(subtask.NAMES)),
        "SUBTASK_UNKNOWN": ("the code of no label", subtask.UNKNOWN),
        "EVENT_KIND": (
            "stored event kinds (the events API's and the event message's `kind`)",
            _by_name(StoredEventKind),
        ),
        "WIRE_EVENT_KINDS": (
            "the controller's event kinds by code (`wire_kind`, lower case)",
            {str(int(k)): k.name.lower() for k in EventKind},
        ),
        "TRIAL_STATUS": ("trial statuses by name (server.models)", _by_name(TrialStatus)),
        "UNFINISHED_TRIAL": ("armed or running", [s.value for s in UNFINISHED_TRIAL]),
        "FINISHED_TRIAL": ("TrialStatus.finished", [s.value for s in TrialStatus if s.finished]),
        "SESSION_STATUS": ("session statuses by name", _by_name(SessionStatus)),
        "RESULTS_STATE": (
            "where a protocol's Results stand (server.schemas.ResultsState)",
            _by_name(ResultsState),
        ),
        "SUPERVISOR": ("controller process states (server.supervisor)", _by_name(SupervisorState)),
        "MESSAGE": (
            "WebSocket message types (server.messages)",
            {t.upper(): t for t in dict.fromkeys(types)},
        ),
        "CONTROLLER_PROCESS": (
            "the state of a controller message",
            {
                "RUNNING": ControllerStarted.model_fields["state"].default,
                "EXITED": ControllerExited.model_fields["state"].default,
            },
        ),
        "CLOSE_UNAUTHORIZED": ("close code of a bad operator token", CLOSE_UNAUTHORIZED),
    }


def render() -> str:
    """The module's text."""
    lines = [
        f"// Generated by `{COMMAND}` from controller.wire, controller.subtask, server.models,",
        "// server.schemas, server.supervisor and server.messages: do not edit (regenerate",
        "// instead; tests/test_ui_constants.py fails when this file is stale).",
        "",
    ]
    for name, (what, value) in constants().items():
        text = json.dumps(value, ensure_ascii=False)
        if isinstance(value, dict | list):
            text = f"Object.freeze({text})"
        lines += [f"/** {what} */", f"export const {name} = {text};", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def stale(path: Path = OUTPUT) -> bool:
    """Whether the file differs from what the Python definitions generate now."""
    try:
        return path.read_text(encoding="utf-8") != render()
    except FileNotFoundError:
        return True


def write(path: Path = OUTPUT) -> bool:
    """Write the file; whether it changed."""
    text = render()
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return True
