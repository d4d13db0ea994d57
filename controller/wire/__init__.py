"""The wire: everything that crosses a process or network boundary, one module per family.

- `records`: the per-cycle record and the event (shared-memory ring, trial log, trial files),
  trial phases, safety flags, event kinds, `SCHEMA_VERSION`;
- `commands`: the command channel's requests, results, replies, error codes and handshake,
  `CHANNEL_VERSION` (server -> controller and back);
- `status`: the status document (controller -> server);
- `faults`: robot fault codes and the controller's fault kinds;
- `robot_udp`: the UDP robot protocol's packets (controller <-> robot).

`from controller.wire import X` keeps working for everything this package exported as a
single module.
"""

from controller.wire.commands import (
    CHANNEL_VERSION,
    COMMAND_TYPES,
    MAX_MESSAGE_BYTES,
    SOURCES,
    Command,
    decode_command,
    parse_command,
)
from controller.wire.faults import Fault, RobotFault
from controller.wire.records import (
    EVENT_DTYPE,
    EVENT_TEXT_BYTES,
    PHASE,
    REACHED_TARGET,
    RECORD_DTYPE,
    SAFETY_WORDS,
    SCHEMA_VERSION,
    STOPPING_FLAGS,
    SURFACE_EVENT_CODE,
    EventKind,
    SafetyFlag,
    TrialPhase,
    decode_text,
    empty_records,
    encode_text,
    layout,
    phase_label,
    safety_words,
    target_index,
)
from controller.wire.status import ControllerStatus

__all__ = [
    "CHANNEL_VERSION",
    "COMMAND_TYPES",
    "EVENT_DTYPE",
    "EVENT_TEXT_BYTES",
    "MAX_MESSAGE_BYTES",
    "PHASE",
    "REACHED_TARGET",
    "RECORD_DTYPE",
    "SAFETY_WORDS",
    "SCHEMA_VERSION",
    "SOURCES",
    "STOPPING_FLAGS",
    "SURFACE_EVENT_CODE",
    "Command",
    "ControllerStatus",
    "EventKind",
    "Fault",
    "RobotFault",
    "SafetyFlag",
    "TrialPhase",
    "decode_command",
    "decode_text",
    "empty_records",
    "encode_text",
    "layout",
    "parse_command",
    "phase_label",
    "safety_words",
    "target_index",
]
