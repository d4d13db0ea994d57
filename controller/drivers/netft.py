"""ATI Net F/T force/torque sensor over the Raw Data Transfer (RDT) protocol (UDP).

The paper's lab reads two ATI Mini45 sensors, each behind a Net F/T box: the interaction sensor
(robot flange to drill, F_int) and the human sensor (handle to drill, F_h). This driver speaks
ATI's public RDT protocol to one box; `parse_netft_url` turns the command line's
`netft://HOST_INTERACTION,HOST_HUMAN` into the two configurations.

Wire layout (big-endian; docs/netft.md gives the sources):

- request, host -> box, 8 bytes: `uint16 header = 0x1234, uint16 command, uint32 sample_count`;
- record, box -> host, 36 bytes: `uint32 rdt_sequence, uint32 ft_sequence, uint32 status,
  int32 Fx, Fy, Fz, Tx, Ty, Tz` in counts (force = counts / counts_per_force).

`read()` never blocks: it drains the non-blocking socket and returns the newest valid sample.
Lost, late, replayed, foreign and malformed datagrams are counted in `stats` and dropped; a
status word with an error bit, or no valid sample for `stale_after_s`, raises `DriverError`.
No background thread: the loop calls `read()` every cycle, which is often enough to drain.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from dataclasses import asdict, dataclass, replace
from typing import Final, Literal

import numpy as np

from controller.drivers.base import DriverError, DriverTimeout, ForceReading, ForceSensor, open_udp
from controller.endpoints import parse_host_port
from controller.errors import InputError

RDT_PORT: Final = 49152
RDT_HEADER: Final = 0x1234
CMD_STOP: Final = 0x0000
CMD_START_REALTIME: Final = 0x0002  # high-speed real-time streaming
CMD_SET_BIAS: Final = 0x0042  # the box's own software bias
SAMPLES_INFINITE: Final = 0

REQUEST: Final = struct.Struct(">HHI")
RECORD: Final = struct.Struct(">III6i")
RECORD_HEADER: Final = struct.Struct(">III")
RECORD_COUNTS: Final = struct.Struct(">6i")
REQUEST_SIZE: Final = REQUEST.size  # 8
RECORD_SIZE: Final = RECORD.size  # 36

STATUS_ERROR: Final = 0x8000_0000  # bit 31: ATI's summary "error" bit
FACTORY_COUNTS_PER_UNIT: Final = 1_000_000.0

# A record at most this many behind the newest is late or replayed; further behind, and
# followed by its successor, it starts a new stream (box reboot, another client's start).
REORDER_WINDOW: Final = 16
# Bound on datagrams handled per read(), so a flood cannot stall the loop.
MAX_DRAIN: Final = 4096
_RECV_BUFFER_BYTES: Final = 64  # > RECORD_SIZE, so an oversized datagram shows as oversized
_START_RESEND_S: Final = 0.1  # UDP may lose the start command: resend this often while waiting

ForceAxis = Literal["fx", "fy", "fz"]
FORCE_AXES: Final[tuple[str, ...]] = ("fx", "fy", "fz")


@dataclass(frozen=True, slots=True)
class NetFTConfig:
    """One Net F/T box.

    counts_per_force / counts_per_torque: the box's "Counts per Force" and "Counts per Torque"
    (web page, or `cfgcpf` / `cfgcpt` in http://BOX/netftapi2.xml), with the box set to N and
    N m. The factory value on a Net F/T is 1,000,000; the lab must copy its box's values.
    drill_axis / drill_sign: the sensor component along the robot's drilling axis +X.
    error_mask: status bits that mean the sample is invalid (default: bit 31, "error").
    """

    host: str
    port: int = RDT_PORT
    name: str = "netft"  # used in messages: "interaction", "human"
    counts_per_force: float = FACTORY_COUNTS_PER_UNIT  # counts per N
    counts_per_torque: float = FACTORY_COUNTS_PER_UNIT  # counts per N m
    stale_after_s: float = 0.05  # read() fails when the newest valid sample is older than this
    connect_timeout_s: float = 1.0  # wait for the first sample after the start command
    tare_samples: int = 64  # samples averaged by tare()
    tare_timeout_s: float = 0.5
    tare_max_spread_n: float | None = None  # refuse to tare when any force moves more than this
    drill_axis: ForceAxis = "fz"
    drill_sign: float = 1.0
    error_mask: int = STATUS_ERROR
    local_host: str = "0.0.0.0"
    local_port: int = 0  # 0: any free port

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise InputError(f"Net F/T {self.name}: host must be a non-empty string")
        if not 1 <= self.port <= 65535:
            raise InputError(f"Net F/T {self.name}: port {self.port} is not in 1..65535")
        if not 0 <= self.local_port <= 65535:
            raise InputError(f"Net F/T {self.name}: local_port {self.local_port} not in 0..65535")
        for label, value in (
            ("counts_per_force", self.counts_per_force),
            ("counts_per_torque", self.counts_per_torque),
            ("stale_after_s", self.stale_after_s),
            ("connect_timeout_s", self.connect_timeout_s),
            ("tare_timeout_s", self.tare_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"Net F/T {self.name}: {label} must be > 0, got {value!r}")
        if self.tare_samples < 1:
            raise InputError(f"Net F/T {self.name}: tare_samples must be >= 1")
        if self.tare_max_spread_n is not None and not self.tare_max_spread_n > 0:
            raise InputError(f"Net F/T {self.name}: tare_max_spread_n must be > 0 or None")
        if self.drill_axis not in FORCE_AXES:
            raise InputError(
                f"Net F/T {self.name}: drill_axis {self.drill_axis!r} is not one of {FORCE_AXES}"
            )
        if self.drill_sign not in (1.0, -1.0):
            raise InputError(f"Net F/T {self.name}: drill_sign must be +1 or -1")
        if not 0 <= self.error_mask <= 0xFFFF_FFFF:
            raise InputError(f"Net F/T {self.name}: error_mask must fit in 32 bits")


@dataclass(slots=True)
class NetFTStats:
    """Datagram counts since the last connect(). Every datagram lands in exactly one bucket."""

    received: int = 0  # datagrams read from the socket
    valid: int = 0  # records accepted as samples
    lost: int = 0  # rdt_sequence numbers skipped (records the network or kernel dropped)
    out_of_order: int = 0  # late or replayed records (sequence not newer than the newest)
    restarts: int = 0  # the box restarted its stream without our start command
    truncated: int = 0  # from the box, shorter than 36 bytes
    oversized: int = 0  # from the box, longer than 36 bytes
    foreign: int = 0  # from an address other than the box
    status_errors: int = 0  # records whose status had an error_mask bit set
    socket_errors: int = 0  # recv errors (e.g. ICMP port unreachable on some systems)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def pack_request(command: int, sample_count: int = SAMPLES_INFINITE) -> bytes:
    """An 8-byte RDT request."""
    return REQUEST.pack(RDT_HEADER, command, sample_count)


def pack_record(
    rdt_sequence: int, ft_sequence: int, status: int, counts: tuple[int, ...] | list[int]
) -> bytes:
    """A 36-byte RDT record; counts = (Fx, Fy, Fz, Tx, Ty, Tz) as int32."""
    return RECORD.pack(
        rdt_sequence & 0xFFFF_FFFF, ft_sequence & 0xFFFF_FFFF, status & 0xFFFF_FFFF, *counts
    )


def _seq_ahead(seq: int, ref: int) -> int:
    """How far uint32 sequence `seq` is ahead of `ref`, as a signed 32-bit difference."""
    d = (seq - ref) & 0xFFFF_FFFF
    return d - 0x1_0000_0000 if d >= 0x8000_0000 else d


def axis_force_n(reading: ForceReading, axis: str, sign: float = 1.0) -> float:
    """One force component of `reading` times sign, N: the drilling-axis force for the loop."""
    if axis == "fx":
        return sign * reading.fx_n
    if axis == "fy":
        return sign * reading.fy_n
    if axis == "fz":
        return sign * reading.fz_n
    raise InputError(f"force axis {axis!r} is not one of {FORCE_AXES}")


class NetFTSensor(ForceSensor):
    """One Net F/T box, streamed over RDT; forces in N, torques in N m, after the tare bias.

    Tare is done here, not in the box: `tare()` averages the next `tare_samples` records and
    subtracts that mean (in counts) from every later sample. See docs/netft.md for why.
    """

    def __init__(self, config: NetFTConfig) -> None:
        self.config = config
        self.stats = NetFTStats()
        self._sock: socket.socket | None = None
        self._box: tuple[str, int] = ("", 0)
        self._buf = bytearray(_RECV_BUFFER_BYTES)
        self._force_scale = 1.0 / config.counts_per_force  # N per count
        self._torque_scale = 1.0 / config.counts_per_torque  # N m per count
        self._bias = [0.0] * 6  # counts
        self._last_seq: int | None = None
        self._restart_candidate: int | None = None
        self._newest_seq = 0
        self._newest_status = 0
        self._newest_counts: tuple[int, ...] = (0, 0, 0, 0, 0, 0)
        # Earliest time the newest valid record can have arrived (monotonic s): the end of the
        # drain before the one that read it. A full socket queue drops the newest datagrams,
        # so a record read now may have waited in the queue since then.
        self._newest_t: float | None = None
        self._empty_t = 0.0  # when a drain last found the socket queue empty
        self._error_status: int | None = None  # first error status seen since the last read()

    # --- lifecycle -------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def box_address(self) -> tuple[str, int]:
        """The box's resolved (IPv4, port); set by connect()."""
        return self._box

    @property
    def local_address(self) -> tuple[str, int]:
        """Our socket's bound (host, port); the box streams to this port."""
        if self._sock is None:
            raise DriverError(f"{self._label()}: not connected")
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    def __enter__(self) -> NetFTSensor:
        self.connect()
        return self

    def connect(self) -> None:
        """Open the socket, start streaming and wait for the first valid sample."""
        if self._sock is not None:
            return
        cfg = self.config
        sock, self._box = open_udp(
            cfg.host, cfg.port, cfg.local_host, cfg.local_port, self._label()
        )
        self._sock = sock
        self.stats = NetFTStats()
        try:
            self.start_streaming()
        except BaseException:
            self._close()
            raise

    def disconnect(self) -> None:
        """Stop streaming and close the socket. Safe to call twice."""
        if self._sock is None:
            return
        try:
            self._send(CMD_STOP)
        except DriverError:
            pass  # closing anyway; the box stops sending when its stream target is unreachable
        self._close()

    def start_streaming(self) -> None:
        """Send the start command (again every 0.1 s) until a valid sample arrives."""
        sock = self._require_socket()
        self._discard_pending(sock)
        self._last_seq = None  # the box numbers each new stream afresh
        self._restart_candidate = None
        self._newest_t = None
        self._error_status = None
        deadline = time.monotonic() + self.config.connect_timeout_s
        resend_at = 0.0
        while True:
            now = time.monotonic()
            if now >= resend_at:
                self._send(CMD_START_REALTIME, SAMPLES_INFINITE)
                resend_at = now + _START_RESEND_S
            self._drain()
            self._raise_pending_error()
            if self._newest_t is not None:
                return
            if now >= deadline:
                raise DriverTimeout(
                    f"{self._label()}: no valid RDT record within "
                    f"{self.config.connect_timeout_s:g} s of the start command "
                    f"(check the IP address, the cable and that RDT is enabled); "
                    f"stats {self.stats.as_dict()}"
                )
            select.select([sock], [], [], max(0.0, min(resend_at, deadline) - now))

    def stop_streaming(self) -> None:
        """Ask the box to stop streaming; read() goes stale stale_after_s later."""
        self._send(CMD_STOP)

    def send_box_bias(self) -> None:
        """Send the RDT set-bias command: the box zeroes its own output at the current load.

        Not used by tare() (see docs/netft.md); offered for labs that bias on the box.
        """
        self._send(CMD_SET_BIAS)

    # --- samples ---------------------------------------------------------------------------

    def read(self) -> ForceReading:
        """The newest valid sample, N and N m, minus the tare bias. Never blocks.

        Raises DriverError when a record since the last call reported a sensor error, or when
        no valid record is known to have arrived within stale_after_s (see age_s).
        """
        self._require_socket()
        self._drain()
        self._raise_pending_error()
        age_s = self.age_s()
        if age_s > self.config.stale_after_s:
            raise DriverError(
                f"{self._label()}: newest valid sample may be {age_s:.3f} s old (stale after "
                f"{self.config.stale_after_s:g} s: the box stopped, or read() was not called "
                f"for that long); stats {self.stats.as_dict()}"
            )
        return self._reading(self._newest_seq, self._newest_status, self._newest_counts)

    def age_s(self) -> float:
        """Upper bound on the newest valid sample's age, s (inf before the first).

        The bound is the time since the drain before the one that read the sample, so
        read() must be called at least every stale_after_s to vouch for freshness.
        """
        if self._newest_t is None:
            return math.inf
        return time.monotonic() - self._newest_t

    def tolerate_age_s(self, age_s: float) -> None:
        if age_s > self.config.stale_after_s:
            self.config = replace(self.config, stale_after_s=age_s)

    def drilling_force_n(self, reading: ForceReading) -> float:
        """The force along the robot's drilling axis +X, N (config drill_axis, drill_sign)."""
        return axis_force_n(reading, self.config.drill_axis, self.config.drill_sign)

    # --- tare ------------------------------------------------------------------------------

    @property
    def bias_counts(self) -> tuple[float, ...]:
        """The tare bias subtracted from every record: (Fx, Fy, Fz, Tx, Ty, Tz) in counts."""
        return tuple(self._bias)

    def tare(self) -> None:
        """Zero the sensor at its current load: average the next tare_samples records.

        Blocks up to tare_timeout_s (call it before a trial, not in the loop). Raises
        DriverTimeout when too few records arrive, DriverError on a sensor error or, with
        tare_max_spread_n set, when a force moved more than that during the window.
        """
        sock = self._require_socket()
        cfg = self.config
        self._drain()  # records queued before this call belong to the past load
        self._raise_pending_error()
        samples: list[tuple[int, ...]] = []
        deadline = time.monotonic() + cfg.tare_timeout_s
        while len(samples) < cfg.tare_samples:
            remaining_s = deadline - time.monotonic()
            if remaining_s <= 0:
                raise DriverTimeout(
                    f"{self._label()}: tare got {len(samples)} of {cfg.tare_samples} samples "
                    f"in {cfg.tare_timeout_s:g} s; stats {self.stats.as_dict()}"
                )
            select.select([sock], [], [], remaining_s)
            self._drain(samples)
            self._raise_pending_error()
        counts = np.asarray(samples[: cfg.tare_samples], dtype=np.float64)
        if cfg.tare_max_spread_n is not None:
            spread_n = float(np.max(np.ptp(counts[:, :3], axis=0))) * self._force_scale
            if spread_n > cfg.tare_max_spread_n:
                raise DriverError(
                    f"{self._label()}: force moved {spread_n:.3f} N during tare (limit "
                    f"{cfg.tare_max_spread_n:g} N): is someone touching the tool?"
                )
        self._bias = [float(v) for v in counts.mean(axis=0)]

    def clear_tare(self) -> None:
        """Forget the tare bias: report the box's output as it is."""
        self._bias = [0.0] * 6

    # --- internals -------------------------------------------------------------------------

    def _label(self) -> str:
        return f"Net F/T {self.config.name!r} at {self.config.host}:{self.config.port}"

    def _require_socket(self) -> socket.socket:
        if self._sock is None:
            raise DriverError(f"{self._label()}: not connected (call connect())")
        return self._sock

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send(self, command: int, sample_count: int = SAMPLES_INFINITE) -> None:
        sock = self._require_socket()
        try:
            sock.sendto(pack_request(command, sample_count), self._box)
        except OSError as exc:
            raise DriverError(
                f"{self._label()}: cannot send command {command:#06x}: {exc}"
            ) from exc

    def _discard_pending(self, sock: socket.socket) -> None:
        """Drop every queued datagram, uncounted: records of an earlier stream."""
        for _ in range(MAX_DRAIN):
            try:
                sock.recv_into(self._buf)
            except BlockingIOError:
                self._empty_t = time.monotonic()
                return
            except OSError:
                continue

    def _raise_pending_error(self) -> None:
        """Raise (once) the first error status a drain saw."""
        status = self._error_status
        if status is None:
            return
        self._error_status = None
        raise DriverError(
            f"{self._label()}: sensor reports an error, status word 0x{status:08X} "
            f"(bits 0x{status & self.config.error_mask:08X} of error mask "
            f"0x{self.config.error_mask:08X}); check the box's web page for the cause "
            f"(saturation, broken gage, supply) before continuing"
        )

    def _reading(self, seq: int, status: int, counts: tuple[int, ...]) -> ForceReading:
        b = self._bias
        fs = self._force_scale
        ts = self._torque_scale
        return ForceReading(
            seq=seq,
            fx_n=(counts[0] - b[0]) * fs,
            fy_n=(counts[1] - b[1]) * fs,
            fz_n=(counts[2] - b[2]) * fs,
            tx_nm=(counts[3] - b[3]) * ts,
            ty_nm=(counts[4] - b[4]) * ts,
            tz_nm=(counts[5] - b[5]) * ts,
            status=status,
        )

    def _drain(self, collect: list[tuple[int, ...]] | None = None) -> None:
        """Read every queued datagram; keep the newest valid record, count the rest.

        collect: if given, every accepted record's counts are appended to it (for tare).
        """
        sock = self._sock
        if sock is None:
            return
        buf = self._buf
        box = self._box
        stats = self.stats
        error_mask = self.config.error_mask
        arrived_after_t = self._empty_t
        for _ in range(MAX_DRAIN):
            try:
                nbytes, addr = sock.recvfrom_into(buf)
            except BlockingIOError:
                self._empty_t = time.monotonic()
                return
            except OSError:
                stats.socket_errors += 1
                continue
            stats.received += 1
            if (addr[0], addr[1]) != box:
                stats.foreign += 1
                continue
            if nbytes != RECORD_SIZE:
                if nbytes < RECORD_SIZE:
                    stats.truncated += 1
                else:
                    stats.oversized += 1
                continue
            seq, _ft_seq, status = RECORD_HEADER.unpack_from(buf, 0)
            if not self._accept_sequence(seq):
                continue
            if status & error_mask:
                stats.status_errors += 1
                if self._error_status is None:
                    self._error_status = status
                continue
            counts = RECORD_COUNTS.unpack_from(buf, RECORD_HEADER.size)
            stats.valid += 1
            self._newest_seq = seq
            self._newest_status = status
            self._newest_counts = counts
            self._newest_t = arrived_after_t
            if collect is not None:
                collect.append(counts)

    def _accept_sequence(self, seq: int) -> bool:
        """Sequence bookkeeping for one well-formed record from the box; True to use it."""
        stats = self.stats
        last = self._last_seq
        if last is None:
            self._last_seq = seq
            return True
        ahead = _seq_ahead(seq, last)
        if ahead > 0:
            stats.lost += ahead - 1
            self._last_seq = seq
            self._restart_candidate = None
            return True
        candidate = self._restart_candidate
        if ahead <= -REORDER_WINDOW and candidate is not None and _seq_ahead(seq, candidate) == 1:
            stats.restarts += 1  # two consecutive records far behind: a new stream
            self._last_seq = seq
            self._restart_candidate = None
            return True
        stats.out_of_order += 1
        self._restart_candidate = seq if ahead <= -REORDER_WINDOW else None
        return False


# --- the command line's sensor URL ----------------------------------------------------------

URL_SCHEME: Final = "netft://"


def parse_netft_url(text: str) -> tuple[NetFTConfig, NetFTConfig]:
    """`netft://HOST_INTERACTION,HOST_HUMAN` -> (interaction config, human config).

    Each host is an IPv4 address or a host name with an optional `:PORT` (default 49152);
    `netft://HOST_INTERACTION,netft://HOST_HUMAN` is read the same way.
    Other settings take their defaults; change them with `dataclasses.replace`.
    Raises InputError on anything else.
    """
    if not isinstance(text, str) or not text.lower().startswith(URL_SCHEME):
        raise InputError(
            f"--sensors {text!r}: expected netft://HOST_INTERACTION,HOST_HUMAN "
            f"(each host may carry :PORT)"
        )
    parts = text[len(URL_SCHEME) :].split(",")
    if len(parts) == 2 and parts[1].lower().startswith(URL_SCHEME):
        parts[1] = parts[1][len(URL_SCHEME) :]  # the spelling netft://A,netft://B
    if len(parts) != 2:
        raise InputError(
            f"--sensors {text!r}: expected two hosts (interaction, human) separated by a comma, "
            f"got {len(parts)}"
        )
    interaction, human = (
        parse_host_port(
            part, f"--sensors {text!r}", subject=f"the {role} sensor's", default_port=RDT_PORT
        )
        for part, role in zip(parts, ("interaction", "human"), strict=True)
    )
    if (interaction[0].lower(), interaction[1]) == (human[0].lower(), human[1]):
        raise InputError(
            f"--sensors {text!r}: the interaction and human sensors are the same box "
            f"{interaction[0]}:{interaction[1]}"
        )
    return (
        NetFTConfig(host=interaction[0], port=interaction[1], name="interaction"),
        NetFTConfig(host=human[0], port=human[1], name="human"),
    )


__all__ = [
    "CMD_SET_BIAS",
    "CMD_START_REALTIME",
    "CMD_STOP",
    "FACTORY_COUNTS_PER_UNIT",
    "RDT_HEADER",
    "RDT_PORT",
    "RECORD_SIZE",
    "REQUEST_SIZE",
    "STATUS_ERROR",
    "NetFTConfig",
    "NetFTSensor",
    "NetFTStats",
    "axis_force_n",
    "pack_record",
    "pack_request",
    "parse_netft_url",
]
