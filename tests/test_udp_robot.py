"""The UDP robot protocol, the UdpRobot driver and the `phrilab sim-robot` peer process.

Real processes and real sockets on 127.0.0.1. Oracles: packet layouts packed and read here with
this file's own struct formats and zlib (independent of the codec), the peer's documented
watchdog and braking rules (v_cmd drops by brake/rate per cycle), kinematics (x moves by the
integral of the commanded velocity) and the drill's inertia between the two force sensors
(F_int - F_h = -m_d a when nothing touches the workpiece).
"""

from __future__ import annotations

import ast
import gc
import math
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from controller.drivers.base import DriverError, DriverTimeout
from controller.drivers.netft import NetFTConfig, NetFTSensor
from controller.drivers.sim import SimRobotConfig
from controller.drivers.udp import UdpRobot, UdpRobotConfig, parse_udp_url
from controller.endpoints import parse_host_port
from controller.errors import InputError
from controller.sim.peer import PeerConfig, RobotPeer
from controller.sim.plant import RobotModel
from controller.wire import PHASE
from controller.wire.robot_udp import (
    BYE,
    COMMAND_SIZE,
    FAULT_BAD_COMMAND,
    FAULT_COMMAND_TIMEOUT,
    FAULT_ESTOP,
    FAULT_NONE,
    FLAG_ESTOP,
    FLAG_RESET,
    HELLO,
    REJECT_REASONS,
    SESSION_SIZE,
    STATE_SIZE,
    STATUS_BRAKING,
    STATUS_LIMITED,
    STATUS_SIM,
    CommandPacket,
    PacketError,
    SessionPacket,
    StatePacket,
    decode,
    packet_error,
)

HOST = "127.0.0.1"
REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 500.0
PERIOD_S = 1.0 / RATE_HZ
READ_S = 0.2  # read_state timeout where timing is not what the test checks (shared cores)
# The peer's watchdog for tests about something else: 50 ms, so a test loop descheduled on
# loaded shared cores does not fault the robot (the 3-cycle default is tested step by step).
LENIENT = ("--watchdog", "25")

# This test's own reading of the layouts in docs/robot-protocol.md (little-endian, CRC last).
STATE_FMT = "<2sBBIIIHHb3xdddddddI"
COMMAND_FMT = "<2sBBIIHbxdI"
SESSION_FMT = "<2sBBIII"


def state_bytes(
    seq: int,
    *,
    ack: int = 0,
    period_us: int = 2000,
    fault: int = 0,
    status: int = 0,
    truth: int = -1,
    t_s: float = 0.0,
    x_m: float = 0.0,
    v_mps: float = 0.0,
    f_int_n: float = math.nan,
    f_h_n: float = math.nan,
    surface_x_m: float = math.nan,
    v_cmd_mps: float = 0.0,
    version: int = 1,
) -> bytes:
    body = struct.pack(
        STATE_FMT[:-1],
        b"PR",
        version,
        1,
        seq,
        ack,
        period_us,
        fault,
        status,
        truth,
        t_s,
        x_m,
        v_mps,
        f_int_n,
        f_h_n,
        surface_x_m,
        v_cmd_mps,
    )
    return body + struct.pack("<I", zlib.crc32(body))


def read_command(data: bytes) -> dict[str, float | int]:
    magic, version, kind, seq, ack, flags, phase, v, crc = struct.unpack(COMMAND_FMT, data)
    assert (magic, version, kind) == (b"PR", 1, 2)
    assert crc == zlib.crc32(data[:-4])
    return {"seq": seq, "ack": ack, "flags": flags, "phase": phase, "v": v}


def same(a: object, b: object) -> bool:
    """Equality with NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


# --- the peer process ------------------------------------------------------------------------


class PeerProcess:
    """`python -m phrilab sim-robot` on a free port; reads its start line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "phrilab", "sim-robot", "--listen", f"{HOST}:0", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 15.0)
        self.start_line = self.proc.stdout.readline() if ready else ""
        found = re.search(rf"udp://{HOST}:(\d+) at ([\d.]+) Hz", self.start_line)
        if found is None:
            self.proc.kill()
            _, err = self.proc.communicate()
            raise AssertionError(f"no start line from sim-robot: {self.start_line!r} {err}")
        self.port = int(found.group(1))
        self.rate_hz = float(found.group(2))
        boxes = re.search(r"Net F/T interaction (\d+), human (\d+)", self.start_line)
        self.netft_ports = (int(boxes.group(1)), int(boxes.group(2))) if boxes else None

    def driver(self, **options: float) -> UdpRobot:
        return UdpRobot(UdpRobotConfig(HOST, self.port, rate_hz=self.rate_hz, **options))  # type: ignore[arg-type]

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            out, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, out, err


@pytest.fixture
def start_peer() -> Iterator[type[PeerProcess]]:
    peers: list[PeerProcess] = []

    class Started(PeerProcess):
        def __init__(self, *args: str) -> None:
            super().__init__(*args)
            peers.append(self)

    yield Started
    for peer in peers:
        peer.stop()


# --- codec -----------------------------------------------------------------------------------

PACKETS = [
    StatePacket(
        seq=123456,
        ack_seq=654,
        period_us=2000,
        fault=1,
        status=STATUS_SIM | STATUS_BRAKING,
        truth=2,
        t_s=12.5,
        x_m=0.2031,
        v_mps=-0.0125,
        f_int_n=-3.25,
        f_h_n=41.0,
        surface_x_m=0.2,
        v_cmd_mps=0.004,
    ),
    StatePacket(seq=0xFFFF_FFFF, ack_seq=0, period_us=1000),  # NaN forces and surface
    CommandPacket(seq=7, ack_seq=123456, v_ref_mps=0.0321, phase=PHASE.CONTACT, flags=FLAG_ESTOP),
    CommandPacket(seq=1, ack_seq=2, v_ref_mps=-0.5, phase=PHASE.NONE, flags=FLAG_RESET),
    SessionPacket(HELLO, 0, 2000),
    SessionPacket(BYE, 99, 0),
]


@pytest.mark.parametrize("packet", PACKETS, ids=lambda p: type(p).__name__)
def test_codec_round_trip(packet: StatePacket | CommandPacket | SessionPacket) -> None:
    data = packet.pack()
    back = decode(data)
    assert type(back) is type(packet)
    for f in fields(packet):
        assert same(getattr(back, f.name), getattr(packet, f.name)), f.name
    assert packet_error(data) is None
    assert struct.unpack("<I", data[-4:])[0] == zlib.crc32(data[:-4])


def test_layouts_match_the_documented_formats() -> None:
    state = PACKETS[0]
    raw = struct.unpack(STATE_FMT, state.pack())
    assert len(state.pack()) == STATE_SIZE == struct.calcsize(STATE_FMT) == 84
    assert raw[:3] == (b"PR", 1, 1)
    assert raw[3:16] == (
        state.seq,
        state.ack_seq,
        state.period_us,
        state.fault,
        state.status,
        state.truth,
        state.t_s,
        state.x_m,
        state.v_mps,
        state.f_int_n,
        state.f_h_n,
        state.surface_x_m,
        state.v_cmd_mps,
    )
    cmd = PACKETS[2]
    assert len(cmd.pack()) == COMMAND_SIZE == struct.calcsize(COMMAND_FMT) == 28
    assert read_command(cmd.pack()) == {
        "seq": 7,
        "ack": 123456,
        "flags": FLAG_ESTOP,
        "phase": PHASE.CONTACT,
        "v": 0.0321,
    }
    hello = struct.unpack(SESSION_FMT, PACKETS[4].pack())
    assert len(PACKETS[4].pack()) == SESSION_SIZE == 16
    assert hello[:5] == (b"PR", 1, HELLO, 0, 2000)
    # A STATE built with this file's format decodes to the same values.
    decoded = decode(state_bytes(5, x_m=0.125, truth=1, fault=2))
    assert isinstance(decoded, StatePacket)
    assert (decoded.seq, decoded.x_m, decoded.truth, decoded.fault) == (5, 0.125, 1, 2)


@pytest.mark.parametrize("packet", PACKETS[::2], ids=lambda p: type(p).__name__)
def test_every_single_bit_flip_is_rejected(packet: StatePacket | CommandPacket) -> None:
    data = packet.pack()
    for i in range(len(data)):
        for bit in range(8):
            bad = bytearray(data)
            bad[i] ^= 1 << bit
            reason = packet_error(bad)
            assert reason is not None, (i, bit)
            expected = {0: "bad_magic", 1: "bad_magic", 2: "bad_version"}.get(i)
            if expected is not None:
                assert reason == expected
            elif i >= 4:
                assert reason == "bad_checksum"
            with pytest.raises(PacketError) as err:
                decode(bytes(bad))
            assert err.value.reason == reason


def test_size_version_and_garbage_checks() -> None:
    data = PACKETS[0].pack()
    for n in range(len(data)):
        assert packet_error(data[:n]) == "truncated"
    assert packet_error(data + b"\0") == "oversized"
    assert packet_error(state_bytes(1, version=2)) == "bad_version"  # valid CRC, newer version
    assert packet_error(b"PR\x01\x09" + bytes(12)) == "wrong_type"
    rng = np.random.default_rng(3)
    for n in (0, 3, 16, 28, 84, 200):
        for _ in range(50):
            assert packet_error(rng.integers(0, 256, n, dtype=np.uint8).tobytes()) is not None
    assert set(REJECT_REASONS) == {
        "truncated",
        "oversized",
        "bad_magic",
        "bad_version",
        "wrong_type",
        "bad_checksum",
    }


@pytest.mark.parametrize(
    ("text", "host", "port"),
    [
        ("udp://127.0.0.1:7600", "127.0.0.1", 7600),
        ("UDP://robot-bridge.lab:30200", "robot-bridge.lab", 30200),
        ("udp://10.0.0.5:1", "10.0.0.5", 1),
    ],
)
def test_parse_udp_url(text: str, host: str, port: int) -> None:
    cfg = parse_udp_url(text, rate_hz=1000.0)
    assert (cfg.host, cfg.port, cfg.rate_hz) == (host, port, 1000.0)
    assert cfg.address == f"udp://{host}:{port}"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("127.0.0.1:7600", "expected udp://HOST:PORT"),
        ("tcp://127.0.0.1:7600", "expected udp://HOST:PORT"),
        ("udp://127.0.0.1", "port is missing"),
        ("udp://:7600", "host is empty"),
        ("udp://127.0.0.1:0", "not in 1..65535"),
        ("udp://127.0.0.1:70000", "not in 1..65535"),
        ("udp://127.0.0.1:76a0", "not a number"),
        ("udp://300.1.1.1:7600", "not a valid IPv4"),
        ("udp://bad_host:7600", "not a valid host name"),
        ("udp://[::1]:7600", "no spaces, paths"),
        ("udp://127.0.0.1:7600/x", "no spaces, paths"),
        ("udp://127.0.0.1 :7600", "no spaces, paths"),
    ],
)
def test_parse_udp_url_rejects(text: str, message: str) -> None:
    with pytest.raises(InputError, match=re.escape(message)):
        parse_udp_url(text)


def test_listen_endpoint_allows_port_zero_and_config_checks() -> None:
    assert parse_host_port("127.0.0.1:0", "--listen", allow_port_zero=True) == ("127.0.0.1", 0)
    with pytest.raises(InputError, match="--robot"):
        parse_host_port("127.0.0.1:0", "--robot")
    for bad in ({"rate_hz": 0.0}, {"timeout_periods": math.nan}, {"max_speed_mps": -1.0}):
        with pytest.raises(InputError):
            UdpRobotConfig(HOST, 7600, **bad)  # type: ignore[arg-type]


# --- the driver against a scripted robot -----------------------------------------------------


class ScriptedRobot:
    """A plain socket playing the robot: answers the HELLO with one STATE, then sends what
    the test tells it to."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.settimeout(2.0)
        self.port = int(self.sock.getsockname()[1])
        self.driver_addr: tuple[str, int] | None = None
        self.hello: bytes = b""
        self._thread = threading.Thread(target=self._answer_hello, daemon=True)
        self._thread.start()

    def _answer_hello(self) -> None:
        self.hello, addr = self.sock.recvfrom(64)
        self.driver_addr = addr
        self.sock.sendto(state_bytes(100, x_m=0.01), addr)

    def send(self, data: bytes) -> None:
        assert self.driver_addr is not None
        self.sock.sendto(data, self.driver_addr)

    def receive(self) -> bytes:
        return self.sock.recv(256)

    def close(self) -> None:
        self._thread.join(timeout=2.0)
        self.sock.close()


@pytest.fixture
def scripted() -> Iterator[tuple[ScriptedRobot, UdpRobot]]:
    robot = ScriptedRobot()
    driver = UdpRobot(UdpRobotConfig(HOST, robot.port, rate_hz=RATE_HZ))
    driver.connect()
    try:
        yield robot, driver
    finally:
        driver.disconnect()
        robot.close()


def test_driver_accounting_of_every_bad_packet(scripted: tuple[ScriptedRobot, UdpRobot]) -> None:
    robot, d = scripted
    assert struct.unpack(SESSION_FMT, robot.hello)[:5] == (b"PR", 1, HELLO, 0, 2000)
    assert d.last_seq == 100
    good = state_bytes(102, x_m=0.02)
    flipped = bytearray(good)
    flipped[40] ^= 0x10
    robot.send(state_bytes(101, x_m=0.011))  # valid, then superseded by 105: skipped
    robot.send(b"not a robot packet at all")  # bad_magic
    robot.send(good[:40])  # truncated
    robot.send(good + b"\0")  # oversized
    robot.send(bytes(flipped))  # bad_checksum
    robot.send(state_bytes(102, version=2))  # bad_version
    robot.send(CommandPacket(1, 1, 0.0).pack())  # wrong_type
    robot.send(state_bytes(101, x_m=0.011))  # replayed: stale
    robot.send(state_bytes(99))  # older: stale
    robot.send(
        state_bytes(
            105,
            ack=3,
            fault=FAULT_ESTOP,
            status=STATUS_SIM,
            truth=2,
            t_s=1.5,
            x_m=0.2031,
            v_mps=-0.01,
            f_int_n=-2.5,
            f_h_n=30.0,
            surface_x_m=0.2,
            v_cmd_mps=0.003,
        )
    )
    state = d.read_state(READ_S)
    assert (state.seq, state.t_s, state.x_m, state.v_mps) == (105, 1.5, 0.2031, -0.01)
    assert (state.f_int_n, state.f_h_n, state.truth, state.fault) == (-2.5, 30.0, 2, FAULT_ESTOP)
    assert state.surface_x_m == 0.2
    assert (d.robot_ack_seq, d.robot_status, d.robot_v_cmd_mps) == (3, STATUS_SIM, 0.003)
    s = d.stats
    assert (s.valid, s.skipped, s.lost, s.stale) == (3, 1, 3, 2)  # 100, 101, 105; 102-104 lost
    assert (s.bad_magic, s.truncated, s.oversized, s.bad_checksum) == (1, 1, 1, 1)
    assert (s.bad_version, s.wrong_type, s.foreign) == (1, 1, 0)

    # A valid STATE from another address is foreign and does not move the sequence baseline.
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    assert robot.driver_addr is not None
    other.sendto(state_bytes(5000), robot.driver_addr)
    other.close()
    robot.send(state_bytes(106))
    assert d.read_state(READ_S).seq == 106
    assert (d.stats.foreign, d.stats.lost) == (1, 3)
    # A replay alone does not count as a new state: the loop times out instead.
    robot.send(state_bytes(106))
    with pytest.raises(DriverTimeout, match="no valid state"):
        d.read_state(0.02)
    s = d.stats
    assert (s.stale, s.timeouts) == (3, 1)
    buckets = s.valid + s.stale + s.foreign + sum(getattr(s, r) for r in REJECT_REASONS)
    assert s.received == buckets == 14
    assert s.dropped == s.received - s.valid


def test_driver_commands_answer_the_newest_state(scripted: tuple[ScriptedRobot, UdpRobot]) -> None:
    robot, d = scripted
    robot.send(state_bytes(101))
    d.read_state(READ_S)
    d.show(PHASE.ARMED)
    assert d.send_command(0.1) == 0.1
    assert read_command(robot.receive()) == {
        "seq": 1,
        "ack": 101,
        "flags": 0,
        "phase": PHASE.ARMED,
        "v": 0.1,
    }
    # The driver's own limits: |v| <= max_speed, non-finite -> 0, e-stop -> 0, reset -> 0.
    assert d.send_command(0.9) == 0.5
    assert read_command(robot.receive())["v"] == 0.5
    assert d.send_command(math.nan) == 0.0
    assert read_command(robot.receive())["v"] == 0.0
    d.set_estop(True)
    assert d.send_command(0.1) == 0.0
    assert read_command(robot.receive()) == {
        "seq": 4,
        "ack": 101,
        "flags": FLAG_ESTOP,
        "phase": PHASE.ARMED,
        "v": 0.0,
    }
    d.set_estop(False)
    d.request_reset()
    assert d.send_command(0.1) == 0.0
    assert read_command(robot.receive())["flags"] == FLAG_RESET
    assert d.send_command(0.1) == 0.1  # the reset flag goes out once
    assert read_command(robot.receive())["flags"] == 0
    assert d.command_seq == 6 and d.stats.commands_sent == 6


def test_connect_times_out_without_a_robot() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind((HOST, 0))
    port = int(silent.getsockname()[1])
    d = UdpRobot(UdpRobotConfig(HOST, port, connect_timeout_s=0.25))
    try:
        with pytest.raises(DriverTimeout, match="no valid state within 0.25 s of HELLO"):
            d.connect()
        assert not d.connected
        silent.settimeout(1.0)
        hellos = []
        while True:
            try:
                hellos.append(silent.recv(64))
            except (TimeoutError, BlockingIOError):
                break
            silent.settimeout(0.01)
        assert len(hellos) >= 2  # re-sent while waiting (UDP may lose one)
    finally:
        silent.close()
    with pytest.raises(DriverError, match="no state to answer"):
        d.send_command(0.0)


# --- the peer's rules, one cycle at a time --------------------------------------------------


class Controller:
    """A plain socket playing the controller against an in-process RobotPeer, stepped by hand
    (loopback delivery is synchronous: a datagram sent before step() is there for it)."""

    def __init__(self, peer: RobotPeer) -> None:
        self.peer = peer
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.settimeout(1.0)
        self.seq = 0

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.peer.address)

    def command(
        self, v: float, flags: int = 0, phase: int = PHASE.NONE, seq: int | None = None
    ) -> None:
        if seq is None:
            self.seq += 1
            seq = self.seq
        self.send(CommandPacket(seq, self.peer.stats.cycles, v, phase, flags).pack())

    def step(self) -> StatePacket:
        self.peer.step()
        state = decode(self.sock.recv(256))
        assert isinstance(state, StatePacket)
        return state


@pytest.fixture
def stepped() -> Iterator[Controller]:
    with RobotPeer(PeerConfig(robot=SimRobotConfig(participant="fast"))) as peer:
        ctl = Controller(peer)
        try:
            yield ctl
        finally:
            ctl.sock.close()


def test_peer_rules_step_by_step(stepped: Controller) -> None:
    ctl, peer = stepped, stepped.peer
    assert peer.config.watchdog_cycles == 3 and peer.config.brake_mps2 == 2.0  # the defaults
    peer.step()  # no controller yet: the plant runs, nothing is sent
    ctl.send(SessionPacket(HELLO, 0, 2000).pack())
    first = ctl.step()
    assert (first.seq, first.ack_seq, first.period_us, first.fault) == (2, 0, 2000, FAULT_NONE)
    assert first.status & STATUS_SIM and not math.isnan(first.f_int_n)
    assert first.t_s == pytest.approx(2 * PERIOD_S)
    # Without a command the watchdog is not armed: a controller may take its time to start.
    assert all(ctl.step().fault == FAULT_NONE for _ in range(10))
    v0 = 0.05
    for _ in range(20):
        ctl.command(v0, phase=PHASE.ARMED)
        state = ctl.step()
        assert (state.ack_seq, state.v_cmd_mps, state.fault) == (ctl.seq, v0, FAULT_NONE)
    assert peer.robot.trials == 1  # the participant saw the trial armed
    last = state.seq
    # Commands stop: two empty cycles are tolerated, the third faults and braking starts.
    assert [ctl.step().fault for _ in range(2)] == [FAULT_NONE, FAULT_NONE]
    fault = ctl.step()
    assert (fault.seq, fault.fault) == (last + 3, FAULT_COMMAND_TIMEOUT)
    dv = 2.0 * PERIOD_S
    braking = [fault] + [ctl.step() for _ in range(15)]
    for k, st in enumerate(braking):
        assert st.v_cmd_mps == pytest.approx(max(0.0, v0 - (k + 1) * dv), abs=1e-12)
        assert bool(st.status & STATUS_BRAKING) == (st.v_cmd_mps != 0.0)
    assert braking[-1].v_cmd_mps == 0.0 and peer.stats.watchdog_faults == 1
    # Latched: commands, and a reset asking for motion, do not clear it; reset with 0 does.
    ctl.command(v0)
    assert ctl.step().fault == FAULT_COMMAND_TIMEOUT
    ctl.command(v0, flags=FLAG_RESET)
    assert ctl.step().fault == FAULT_COMMAND_TIMEOUT and peer.stats.rejected_resets == 1
    ctl.command(0.0, flags=FLAG_RESET)
    assert ctl.step().fault == FAULT_NONE and peer.stats.resets == 1
    ctl.command(v0)
    assert ctl.step().v_cmd_mps == v0
    # Replayed (stale) commands are ignored: without new ones the watchdog counts on.
    for _ in range(3):
        ctl.command(0.3, seq=ctl.seq)
        replayed = ctl.step()
    assert replayed.fault == FAULT_COMMAND_TIMEOUT and peer.stats.stale == 3
    assert replayed.ack_seq == ctl.seq
    ctl.command(0.0, flags=FLAG_RESET)
    ctl.step()
    # The robot's own speed limit, the e-stop flag and a non-finite v_ref.
    ctl.command(0.9)
    limited = ctl.step()
    assert limited.v_cmd_mps == peer.config.max_speed_mps and limited.status & STATUS_LIMITED
    ctl.command(0.1, flags=FLAG_ESTOP)
    assert ctl.step().fault == FAULT_ESTOP
    ctl.command(0.0, flags=FLAG_RESET | FLAG_ESTOP)  # reset while still asserting: refused
    assert ctl.step().fault == FAULT_ESTOP
    ctl.send(SessionPacket(HELLO, 0, 2000).pack())  # a new session keeps an e-stop latched
    assert ctl.step().fault == FAULT_ESTOP
    ctl.command(0.0, flags=FLAG_RESET)
    assert ctl.step().fault == FAULT_NONE
    ctl.command(math.nan)
    assert ctl.step().fault == FAULT_BAD_COMMAND
    # BYE: the stream stops and the robot brakes to rest, without a fault.
    ctl.command(0.0, flags=FLAG_RESET)
    ctl.step()
    ctl.command(v0)
    ctl.step()
    ctl.send(SessionPacket(BYE, ctl.seq).pack())
    sent = peer.stats.states_sent
    for _ in range(30):
        peer.step()
    assert peer.stats.states_sent == sent and peer.client is None
    assert peer.fault == FAULT_NONE and peer.v_cmd_mps == 0.0
    st = peer.stats
    handled = st.commands + st.superseded + st.stale + st.foreign + st.hellos + st.byes
    assert st.received == handled + sum(st.rejected.values())


# --- the driver against the real peer process ------------------------------------------------


def _run_peer_against(
    peer: RobotPeer,
    answer: Callable[[int, StatePacket], float | None],
    n: int,
    delay_s: float = 0.0,
) -> list[StatePacket]:
    """peer.run() in a thread, this thread the controller: HELLO, then n states, each
    answered (after delay_s) with answer(i, state) unless that is None."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((HOST, 0))
    sock.settimeout(2.0)
    stop = threading.Event()
    collecting = gc.isenabled()
    gc.disable()  # a full collection of the test process would stall both sides for ms
    period_us = int(round(1e6 / peer.config.rate_hz))
    sock.sendto(SessionPacket(HELLO, 0, period_us).pack(), peer.address)
    runner = threading.Thread(target=peer.run, args=(stop.is_set,), daemon=True)
    runner.start()
    states: list[StatePacket] = []
    try:
        for i in range(n):
            state = decode(sock.recv(256))
            assert isinstance(state, StatePacket)
            states.append(state)
            v = answer(i, state)
            if v is not None:
                if delay_s:
                    time.sleep(delay_s)
                sock.sendto(CommandPacket(i + 1, state.seq, v, PHASE.ARMED, 0).pack(), peer.address)
    finally:
        stop.set()
        runner.join(timeout=5)
        sock.close()
        if collecting:
            gc.enable()
    assert not runner.is_alive()
    return states


def _ramp(i: int, state: StatePacket) -> float:
    return 0.01 * (i % 7) - 0.02


def test_peer_run_gives_the_numbers_of_step() -> None:
    """run() sends each state at its cycle's start and steps the plant once the answer is in;
    the states are those of step() (receive, plant, send at once) under the same commands."""
    cfg = PeerConfig(rate_hz=100.0, robot=SimRobotConfig(participant="fast"))
    for _attempt in range(3):
        # Every answer must beat its deadline (7.5 ms here) for the states to match step()'s;
        # a run in which the machine stalled this process past one is made again.
        with RobotPeer(cfg) as peer:
            live = _run_peer_against(peer, _ramp, 80)
            if peer.stats.late_commands == 0:
                break
    assert peer.stats.late_commands == 0 and peer.stats.watchdog_faults == 0
    timing = peer.timing()  # the cycle starts run() recorded: periods of 10 ms
    assert timing.cycles >= 80 and 9_000 < timing.period_p50_us < 11_000
    assert timing.period_max_us < 1e6 and timing.late_p50_us < 5_000
    with RobotPeer(cfg) as peer:
        ctl = Controller(peer)
        try:
            ctl.send(SessionPacket(HELLO, 0, 10_000).pack())
            stepped = [ctl.step()]
            for i in range(1, 80):
                state = stepped[-1]
                ctl.send(CommandPacket(i, state.seq, _ramp(i - 1, state), PHASE.ARMED, 0).pack())
                stepped.append(ctl.step())
        finally:
            ctl.sock.close()
    assert [s.seq for s in live] == [s.seq for s in stepped]
    for a, b in zip(live, stepped, strict=True):
        assert (a.x_m, a.v_mps, a.v_cmd_mps, a.f_int_n, a.t_s) == (
            b.x_m,
            b.v_mps,
            b.v_cmd_mps,
            b.f_int_n,
            b.t_s,
        )
    # the commands moved the robot: the check above compared something
    assert len({round(s.v_cmd_mps, 6) for s in live}) >= 5


def test_peer_run_late_answers_keep_the_watchdog_fed() -> None:
    """Answers that come after the quarter-period guard are applied a cycle later (counted
    late), still feed the watchdog, and never fault the robot."""
    cfg = PeerConfig(rate_hz=100.0, robot=SimRobotConfig(participant="fast"))
    with RobotPeer(cfg) as peer:
        states = _run_peer_against(peer, lambda i, s: 0.01, 40, delay_s=0.0085)
        assert peer.stats.late_commands > 10
        assert peer.stats.watchdog_faults == 0
    assert all(s.fault == FAULT_NONE for s in states)
    assert states[-1].v_cmd_mps == pytest.approx(0.01)


def test_closed_loop_with_the_peer_process(start_peer: type[PeerProcess]) -> None:
    peer = start_peer("--participant", "fast", "--rate", "500", *LENIENT)
    d = peer.driver()
    v_cmd = 0.02
    with d:
        assert d.paces_loop and d.state_timeout_s == pytest.approx(2.5 * PERIOD_S)
        states, acks, sent = [], [], []
        t0 = time.monotonic()
        for i in range(600):  # 1.2 s at 500 Hz
            state = d.read_state(READ_S)
            states.append(state)
            acks.append(d.robot_ack_seq)
            d.send_command(v_cmd if i >= 100 else 0.0)
            sent.append(d.command_seq)
        wall_s = time.monotonic() - t0
        stats = d.stats
        quality = d.link_quality()
    seqs = np.array([s.seq for s in states])
    t = np.array([s.t_s for s in states])
    x = np.array([s.x_m for s in states])
    assert np.all(np.diff(seqs) > 0)
    # The robot's clock: one period per cycle (skipped states included).
    assert np.allclose(np.diff(t), np.diff(seqs) * PERIOD_S, atol=1e-9)
    assert 0.5 * RATE_HZ < (seqs[-1] - seqs[0]) / wall_s < 1.1 * RATE_HZ  # slower when loaded
    assert stats.lost == 0 and stats.timeouts == 0
    assert stats.valid == len(states) + stats.skipped + 1  # + the state connect() waited for
    assert 0.5 < quality <= 1.0
    # The robot echoes the command it accepted: normally the one answering the previous state.
    echoes = np.array(acks[1:]) == np.array(sent[:-1])
    assert echoes.mean() > 0.9
    assert all(s.fault == FAULT_NONE and s.truth in (0, 1, 2) for s in states)
    assert all(not math.isnan(s.f_int_n) and s.surface_x_m == 0.2 for s in states)
    # Kinematics: x follows the integral of the commanded velocity, behind the robot's lag.
    lag_s = 1.0 / RobotModel().bandwidth_rad_s + RobotModel().delay_s + PERIOD_S
    moved_m = x[-1] - x[100]
    expected_m = v_cmd * (t[-1] - t[100] - lag_s)
    assert moved_m == pytest.approx(expected_m, rel=0.05)
    assert abs(x[99] - x[0]) < 1e-6  # still while commanded 0
    rc, out, _ = peer.stop(signal.SIGINT)
    assert rc == 0
    assert re.search(r"stopped after \d+ cycles .* period p50 \d+ us, p99 \d+ us", out)
    assert re.search(r", [1-9]\d* commands", out)


def run_cycles(d: UdpRobot, n: int, v: float | None) -> list[tuple[int, int, int, float, float]]:
    """n cycles: (seq, fault, status, v_cmd, v) per state; commands v (None: send nothing)."""
    rows = []
    for _ in range(n):
        s = d.read_state(READ_S)
        rows.append((s.seq, s.fault, d.robot_status, d.robot_v_cmd_mps, s.v_mps))
        if v is not None:
            d.send_command(v)
    return rows


def test_peer_watchdog_brakes_latches_and_resets(start_peer: type[PeerProcess]) -> None:
    watchdog, dv = 10, 2.0 * PERIOD_S  # 20 ms: robust to a loaded machine
    peer = start_peer("--rate", "500", "--brake", "2.0", "--watchdog", str(watchdog))
    v0 = 0.05
    with peer.driver() as d:
        moving = run_cycles(d, 150, v0)
        assert all(r[1] == FAULT_NONE for r in moving)
        assert moving[-1][3] == v0  # the robot applies v_ref as commanded
        last_answered = moving[-1][0]
        stopped = run_cycles(d, 120, None)  # commands stop
        onset = next(i for i, r in enumerate(stopped) if r[1] == FAULT_COMMAND_TIMEOUT)
        faults = stopped[onset:]
        assert all(r[1] == FAULT_COMMAND_TIMEOUT for r in faults)
        first = faults[0][0]
        # Cycle s+1 consumes the last command; `watchdog` empty cycles later the robot faults.
        assert last_answered + watchdog + 1 <= first <= last_answered + watchdog + 3
        # Braking at brake_mps2 from v0, starting in the fault cycle; then at rest.
        for seq, _, status, v_cmd, _ in faults:
            expected = max(0.0, v0 - (seq - first + 1) * dv)
            assert v_cmd == pytest.approx(expected, abs=1e-12)
            assert bool(status & STATUS_BRAKING) == (expected > 0)
        assert faults[-1][3] == 0.0 and abs(faults[-1][4]) < 1e-3  # measured v at rest too
        # Latched: commands alone do not restart the robot.
        latched = run_cycles(d, 30, v0)
        assert all(r[1] == FAULT_COMMAND_TIMEOUT and r[3] == 0.0 for r in latched)
        d.request_reset()
        resumed = run_cycles(d, 30, v0)
        assert resumed[-1][1] == FAULT_NONE and resumed[-1][3] == v0
        # The e-stop flag latches FAULT_ESTOP the same way; release alone does not clear it.
        d.set_estop(True)
        estopped = run_cycles(d, 40, v0)
        assert estopped[-1][1] == FAULT_ESTOP and estopped[-1][3] == 0.0
        d.set_estop(False)
        assert run_cycles(d, 5, v0)[-1][1] == FAULT_ESTOP
        d.request_reset()
        assert run_cycles(d, 10, v0)[-1][1] == FAULT_NONE
        run_cycles(d, 120, None)  # time out once more, then reconnect below
    # A new HELLO (a new controller) clears a command timeout.
    with peer.driver() as d2:
        assert run_cycles(d2, 3, 0.0)[-1][1] == FAULT_NONE


def test_peer_ignores_commands_from_another_address(start_peer: type[PeerProcess]) -> None:
    peer = start_peer(*LENIENT)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with peer.driver() as d:
            rows = []
            for i in range(100):
                s = d.read_state(READ_S)
                rows.append((s.x_m, d.robot_v_cmd_mps))
                intruder.sendto(CommandPacket(i + 1, s.seq, 0.3).pack(), (HOST, peer.port))
                d.send_command(0.0)
        assert all(v_cmd == 0.0 for _, v_cmd in rows)
        assert abs(rows[-1][0] - rows[0][0]) < 1e-6
    finally:
        intruder.close()
    time.sleep(0.2)  # let the peer handle what is queued
    _, _, err = peer.stop()
    stats = ast.literal_eval(err.split("sim-robot stats: ", 1)[1])
    assert stats["foreign"] == 100
    assert stats["commands"] + stats["superseded"] == 100  # the last one may go with the BYE
    assert stats["received"] == 200 + stats["hellos"] + stats["byes"]  # every datagram handled


def test_kill_9_peer_times_out_within_three_cycles(start_peer: type[PeerProcess]) -> None:
    peer = start_peer()
    with peer.driver() as d:
        run_cycles(d, 100, 0.0)
        peer.proc.kill()  # SIGKILL, not reaped yet: the loop carries on at once
        after_kill = 0
        while True:
            t_call = time.monotonic()
            try:
                d.read_state(d.state_timeout_s)
            except DriverTimeout:
                t_raise = time.monotonic()
                break
            d.send_command(0.0)
            after_kill += 1
            assert after_kill < 10, "states kept coming after kill -9"
        since_state_s = d.seconds_since_state() - (time.monotonic() - t_raise)
    peer.proc.wait()
    assert after_kill <= 3  # what was already queued
    assert d.state_timeout_s < 3 * PERIOD_S
    assert t_raise - t_call >= d.state_timeout_s
    assert since_state_s < 3 * PERIOD_S + 0.05  # 3 cycles, plus scheduling on shared cores
    assert d.stats.timeouts == 1


def test_garbage_during_the_loop_is_counted_and_dropped(start_peer: type[PeerProcess]) -> None:
    peer = start_peer("--participant", "fast", *LENIENT)
    injector = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = dict.fromkeys(("bad_magic", "truncated", "bad_checksum", "foreign"), 0)
    try:
        with peer.driver() as d:
            addr = ("127.0.0.1", d.local_address[1])
            x0 = d.read_state(READ_S).x_m
            for i in range(300):
                last = d.last_seq or 0
                replay = state_bytes(last, x_m=1.0)
                kind = ("bad_magic", "truncated", "bad_checksum", "foreign")[i % 4]
                if kind == "bad_magic":
                    injector.sendto(bytes(range(8 + i % 200)), addr)
                elif kind == "truncated":
                    injector.sendto(b"PR\x01\x01" + bytes(i % 50), addr)
                elif kind == "bad_checksum":
                    injector.sendto(replay[:-1] + bytes([replay[-1] ^ 1]), addr)
                else:
                    injector.sendto(replay, addr)  # a replayed state from another socket
                sent[kind] += 1
                state = d.read_state(READ_S)
                assert state.x_m < 0.5  # never the injected x = 1.0
                d.send_command(0.02)
            d.read_state(READ_S)  # drain what the last cycle injected
            s = d.stats
            x1 = state.x_m
    finally:
        injector.close()
    assert (s.bad_magic, s.truncated, s.bad_checksum, s.foreign) == tuple(sent.values())
    assert s.lost == 0 and s.timeouts == 0 and s.stale == 0
    assert x1 - x0 > 0.01  # the loop kept driving the robot


def test_rate_mismatch_is_refused(start_peer: type[PeerProcess]) -> None:
    peer = start_peer("--rate", "500")
    d = UdpRobot(UdpRobotConfig(HOST, peer.port, rate_hz=1000.0))
    with pytest.raises(DriverError, match="robot runs at 500 Hz .* loop expects 1000 Hz"):
        d.connect()
    assert not d.connected


def test_netft_boxes_through_the_peer(start_peer: type[PeerProcess]) -> None:
    peer = start_peer("--netft", "0,0", "--surface", "0.3", *LENIENT)
    assert peer.netft_ports is not None
    port_int, port_h = peer.netft_ports
    cfg = NetFTConfig(host=HOST, port=port_int, name="interaction", stale_after_s=1.0)
    accel = 1.5  # m/s^2
    seg_s = 0.2

    def v_ref(t_s: float) -> float:
        """Rest, accelerate, cruise, decelerate, rest: seg_s each, in robot time."""
        k, u = divmod(t_s, seg_s)
        return accel * seg_s * {1: u / seg_s, 2: 1.0, 3: 1.0 - u / seg_s}.get(int(k), 0.0)

    with (
        peer.driver() as robot,
        NetFTSensor(cfg) as interaction,
        NetFTSensor(replace(cfg, port=port_h, name="human")) as human,
    ):
        interaction.tare()
        human.tare()
        # Nobody holds the handle (no trial armed): only the drill's inertia loads F_int.
        rows = []
        t0 = robot.read_state(READ_S).t_s
        while True:
            state = robot.read_state(READ_S)
            t = state.t_s - t0
            fi, fh = interaction.read(), human.read()
            rows.append((t, state.v_mps, fi.fz_n, fh.fz_n, state.f_int_n, state.f_h_n))
            if t > 5 * seg_s:
                break
            robot.send_command(v_ref(t))
    arr = np.array(rows)
    t, v, f_int, f_h = arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]
    assert np.all(np.isnan(arr[:, 4])) and np.all(np.isnan(arr[:, 5]))  # STATE: no forces
    a = np.gradient(v, t)
    m_d = RobotModel().drill_kg
    # The second half of the accelerating, cruising and decelerating segments.
    for k, sign in ((1, -1), (2, 0), (3, 1)):
        window = (t > (k + 0.5) * seg_s) & (t < (k + 1) * seg_s)
        assert window.sum() > 10
        mean_int = float(np.mean(f_int[window]))
        assert mean_int == pytest.approx(-m_d * float(np.mean(a[window])), abs=0.3)
        if sign:
            assert sign * mean_int > 0.5 * m_d * accel
        assert abs(float(np.mean(f_h[window]))) < 0.3  # the human sensor feels no inertia
    assert interaction.stats.lost == 0 and human.stats.lost == 0
    assert interaction.stats.valid > 0.9 * len(rows)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_peer_exits_cleanly_on_signals(start_peer: type[PeerProcess], sig: int) -> None:
    peer = start_peer("--netft", "0,0")
    assert peer.rate_hz == 500.0 and peer.netft_ports is not None
    time.sleep(0.1)
    rc, out, err = peer.stop(sig)
    assert rc == 0
    assert "sim-robot stopped after" in out
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "127.0.0.1"], "--listen '127.0.0.1': expected HOST:PORT"),
        (["--netft", "49152"], "--netft '49152': expected two ports"),
        (["--rate", "0"], "rate 0.0 Hz not in 1..4000"),
        (["--participant", "fast", "--material", "granite"], "unknown material"),
    ],
)
def test_peer_refuses_bad_arguments(args: list[str], message: str) -> None:
    cmd = [sys.executable, "-m", "phrilab", "sim-robot", *args]
    if "--listen" not in args:
        cmd += ["--listen", f"{HOST}:0"]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert done.stderr.startswith("phrilab sim-robot: error: ")
    assert message in done.stderr
