"""The UDP robot protocol: packet layouts and their codec (docs/robot-protocol.md).

A robot (the simulated peer `phrilab sim-robot`, or a bridge in front of a real robot) sends a
STATE packet every cycle on its own clock; the controller answers each with a COMMAND.
Every packet: little-endian, fixed size, `b"PR"` magic, protocol version, type byte, the
sender's uint32 sequence number, and a CRC-32 (zlib) of all preceding bytes as its last field.

- STATE   robot -> controller, 84 bytes: seq, last command seq received, period (us), fault
          (a RobotFault code), status bits, truth, t_s, x_m, v_mps, F_int and F_h in N (NaN
          without sensors), surface_x_m (NaN unless simulated), the velocity the robot applies;
- COMMAND controller -> robot, 28 bytes: seq, state seq answered, flags (e-stop, reset),
          trial phase shown to the participant, v_ref_mps;
- HELLO / BYE controller -> robot, 16 bytes: start (restart) / end the state stream.

The driver (controller.drivers.udp) and the simulated peer (controller.sim.peer) both use it;
`VERSION` is the protocol version both sides check.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Final

from controller.errors import InputError
from controller.wire.faults import RobotFault
from controller.wire.records import PHASE

MAGIC: Final = b"PR"
VERSION: Final = 1

# Packet types (byte 3).
STATE: Final = 1
COMMAND: Final = 2
HELLO: Final = 3
BYE: Final = 4
TYPE_NAMES: Final = {STATE: "STATE", COMMAND: "COMMAND", HELLO: "HELLO", BYE: "BYE"}

HEADER: Final = struct.Struct("<2sBBI")  # magic, version, type, seq
STATE_BODY: Final = struct.Struct("<2sBBIIIHHb3xddddddd")  # everything before the CRC
COMMAND_BODY: Final = struct.Struct("<2sBBIIHbxd")
SESSION_BODY: Final = struct.Struct("<2sBBII")  # HELLO and BYE
CRC: Final = struct.Struct("<I")
STATE_SIZE: Final = STATE_BODY.size + CRC.size  # 84
COMMAND_SIZE: Final = COMMAND_BODY.size + CRC.size  # 28
SESSION_SIZE: Final = SESSION_BODY.size + CRC.size  # 16
SIZES: Final = {STATE: STATE_SIZE, COMMAND: COMMAND_SIZE, HELLO: SESSION_SIZE, BYE: SESSION_SIZE}

# COMMAND flags.
FLAG_ESTOP: Final = 1 << 0  # e-stop asserted: the robot stops and latches FAULT_ESTOP
FLAG_RESET: Final = 1 << 1  # clear a latched fault (honoured only with v_ref = 0, no e-stop)

# STATE status bits.
STATUS_SIM: Final = 1 << 0  # the robot is a simulation: truth and surface are meaningful
STATUS_BRAKING: Final = 1 << 1  # the robot is stopping on its own (fault, no controller)
STATUS_LIMITED: Final = 1 << 2  # the last v_ref was clamped to the robot's speed limit

# STATE fault codes (latched by the robot until a COMMAND with FLAG_RESET): the RobotFault codes.
FAULT_NONE: Final = int(RobotFault.NONE)
FAULT_COMMAND_TIMEOUT: Final = int(RobotFault.COMMAND_TIMEOUT)  # no COMMAND for the watchdog
FAULT_ESTOP: Final = int(RobotFault.ESTOP)  # a COMMAND asserted the e-stop flag
FAULT_BAD_COMMAND: Final = int(RobotFault.BAD_COMMAND)  # a COMMAND carried a non-finite v_ref
FAULT_NAMES: Final = {int(f): f.label for f in RobotFault}

DEFAULT_PORT: Final = 7600
U32: Final = 0xFFFF_FFFF  # sequence numbers wrap at 2^32

# Why a datagram was dropped, in the order the checks run.
REJECT_REASONS: Final = (
    "truncated",  # shorter than its type's size (or than a header)
    "oversized",  # longer than its type's size
    "bad_magic",  # not this protocol
    "bad_version",  # another protocol version
    "wrong_type",  # unknown type, or a type this side does not receive
    "bad_checksum",  # CRC-32 mismatch
)


class PacketError(InputError):
    """A datagram that is not a valid packet; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class StatePacket:
    """Robot -> controller, once per robot cycle. Robot frame, drilling axis X, SI units."""

    seq: int  # robot cycle number (uint32, +1 per cycle, never restarts while running)
    ack_seq: int  # seq of the last COMMAND the robot accepted, 0 before the first
    period_us: int  # the robot's cycle period, us
    fault: int = FAULT_NONE  # FAULT_* code, latched until reset
    status: int = 0  # STATUS_* bits
    truth: int = -1  # ground-truth subtask (controller.subtask codes), -1 unless simulated
    t_s: float = 0.0  # robot clock, s
    x_m: float = 0.0
    v_mps: float = 0.0
    f_int_n: float = math.nan  # interaction force F_int, N; NaN when the robot has no sensor
    f_h_n: float = math.nan  # human force F_h, N; NaN when the robot has no sensor
    surface_x_m: float = math.nan  # workpiece surface position, m; NaN unless simulated
    v_cmd_mps: float = 0.0  # velocity the robot is applying (after its limits and braking)

    def pack(self) -> bytes:
        body = STATE_BODY.pack(
            MAGIC,
            VERSION,
            STATE,
            self.seq & U32,
            self.ack_seq & U32,
            self.period_us,
            self.fault,
            self.status,
            self.truth,
            self.t_s,
            self.x_m,
            self.v_mps,
            self.f_int_n,
            self.f_h_n,
            self.surface_x_m,
            self.v_cmd_mps,
        )
        return body + CRC.pack(zlib.crc32(body))


@dataclass(frozen=True, slots=True)
class CommandPacket:
    """Controller -> robot, answering one STATE."""

    seq: int  # the controller's command number (uint32, from 1 after each HELLO)
    ack_seq: int  # seq of the STATE this command answers
    v_ref_mps: float  # velocity reference along X, m/s
    phase: int = PHASE.NONE  # TrialPhase shown to the participant (the sim's participant sees it)
    flags: int = 0  # FLAG_* bits

    def pack(self) -> bytes:
        body = COMMAND_BODY.pack(
            MAGIC,
            VERSION,
            COMMAND,
            self.seq & U32,
            self.ack_seq & U32,
            self.flags,
            self.phase,
            self.v_ref_mps,
        )
        return body + CRC.pack(zlib.crc32(body))


@dataclass(frozen=True, slots=True)
class SessionPacket:
    """Controller -> robot: HELLO (start streaming STATE to my address) or BYE (stop)."""

    kind: int  # HELLO or BYE
    seq: int = 0
    period_us: int = 0  # the period the controller expects, us; 0 = any

    def pack(self) -> bytes:
        body = SESSION_BODY.pack(MAGIC, VERSION, self.kind, self.seq & U32, self.period_us)
        return body + CRC.pack(zlib.crc32(body))


Packet = StatePacket | CommandPacket | SessionPacket


def packet_error(data: bytes | bytearray | memoryview, nbytes: int | None = None) -> str | None:
    """Why `data[:nbytes]` is not a valid packet (one of REJECT_REASONS), or None if it is."""
    n = len(data) if nbytes is None else nbytes
    if n < HEADER.size:
        return "truncated"
    if data[0:2] != MAGIC:
        return "bad_magic"
    if data[2] != VERSION:
        return "bad_version"
    size = SIZES.get(data[3])
    if size is None:
        return "wrong_type"
    if n != size:
        return "truncated" if n < size else "oversized"
    mv = memoryview(data)
    if zlib.crc32(mv[: size - CRC.size]) != CRC.unpack_from(mv, size - CRC.size)[0]:
        return "bad_checksum"
    return None


def decode(data: bytes | bytearray | memoryview) -> Packet:
    """A packet from one datagram; PacketError (with its reason) for anything invalid."""
    reason = packet_error(data)
    if reason is not None:
        kind = data[3] if len(data) >= HEADER.size else None
        raise PacketError(
            reason,
            f"invalid robot packet ({reason}): {len(data)} bytes, type {kind}, "
            f"head {bytes(data[:8]).hex()}",
        )
    kind = data[3]
    if kind == STATE:
        f = STATE_BODY.unpack_from(data)
        return StatePacket(*f[3:])
    if kind == COMMAND:
        _, _, _, seq, ack, flags, phase, v = COMMAND_BODY.unpack_from(data)
        return CommandPacket(seq=seq, ack_seq=ack, v_ref_mps=v, phase=phase, flags=flags)
    _, _, kind, seq, period_us = SESSION_BODY.unpack_from(data)
    return SessionPacket(kind=kind, seq=seq, period_us=period_us)


def seq_ahead(seq: int, ref: int) -> int:
    """How far uint32 sequence `seq` is ahead of `ref`, as a signed 32-bit difference."""
    d = (seq - ref) & U32
    return d - 0x1_0000_0000 if d >= 0x8000_0000 else d


def period_us(rate_hz: float) -> int:
    return int(round(1e6 / rate_hz))


__all__ = [
    "BYE",
    "COMMAND",
    "COMMAND_BODY",
    "COMMAND_SIZE",
    "CRC",
    "DEFAULT_PORT",
    "FAULT_BAD_COMMAND",
    "FAULT_COMMAND_TIMEOUT",
    "FAULT_ESTOP",
    "FAULT_NAMES",
    "FAULT_NONE",
    "FLAG_ESTOP",
    "FLAG_RESET",
    "HEADER",
    "HELLO",
    "MAGIC",
    "REJECT_REASONS",
    "SESSION_BODY",
    "SESSION_SIZE",
    "SIZES",
    "STATE",
    "STATE_BODY",
    "STATE_SIZE",
    "STATUS_BRAKING",
    "STATUS_LIMITED",
    "STATUS_SIM",
    "TYPE_NAMES",
    "U32",
    "VERSION",
    "CommandPacket",
    "Packet",
    "PacketError",
    "SessionPacket",
    "StatePacket",
    "decode",
    "packet_error",
    "period_us",
    "seq_ahead",
]
