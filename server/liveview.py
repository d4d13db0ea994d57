"""The live view: what the controller sees, while it happens, in a browser (viser).

    from server.liveview import LiveView
    live = LiveView("data", host="127.0.0.1", port=8080)
    live.start()            # the viser server and the feed thread; nothing runs at import
    live.url                # "http://127.0.0.1:8080" (the port viser really bound)
    live.stop()

A feed thread is one more reader of the controller's shared-memory stream (the controller
never waits for it). At a fixed update rate (25 Hz) it reads every new record, folds them
into min/max bins of 10 ms of controller time (the last 30 s are kept), and re-sends the
selected window of each uPlot plot, at most 500 bins (1000 points) per series whatever the
window length. A late tick is skipped, never caught up: each push is built from the newest
data, and viser replaces a not-yet-sent update of a plot by the newer one.

Shown: rolling plots of F_h and F_int, v and v_ref, the three class probabilities with the
raw and processed labels, b and alpha, depth against the target; a 3-D scene (the
workpiece, the drill moving along X coloured by the processed subtask, the hole growing with
depth); the trial, condition, phase and loop statistics in the panel. If the controller
stops or restarts, the panel says "controller offline" and the feed reattaches to the new
stream by itself. See docs/liveview.md.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from controller.errors import InputError
from controller.stream import StreamError, stream_name
from controller.subtask import IDLE
from controller.subtask import name as subtask_name
from controller.wire import PHASE, EventKind, TrialPhase, decode_text, phase_label
from server.follower import StreamFollower

if TYPE_CHECKING:  # viser is imported by LiveView.start(), never at import time
    import viser

log = logging.getLogger(__name__)

BIN_S: Final = 0.01
"""Base bin width, s of controller time: 100 bins per second, each a (min, max) pair."""
SPAN_S: Final = 30.0
"""How much controller time the buffer keeps, s (the longest window)."""
MAX_BINS: Final = 500
"""Bins sent per series and push at most; longer windows merge base bins (20 s: 4 per bin)."""
WINDOW_MIN_S: Final = 5
WINDOW_MAX_S: Final = 30
WINDOW_DEFAULT_S: Final = 10
PLOT_ASPECT: Final = 3.6
"""Width / height of each plot (at 1366x768 the last two are below the fold: docs/liveview.md)."""
UPDATE_HZ: Final = 25.0
"""Plot pushes per second (the issue asks for at least 20)."""
EVENTS_SHOWN: Final = 6
PANEL_PERIOD_S: Final = 0.5
"""The panel's numbers are refreshed this often; a new trial, phase or label at once."""
DRILL_STEP_M: Final = 1e-4
"""The drill is moved in the scene when it moved this much (finer is invisible)."""

# Subtask colours, shared by the plots and the scene: idle grey, driving blue, contact orange.
SUBTASK_RGB: Final = {0: (140, 140, 140), 1: (31, 119, 180), 2: (255, 127, 14)}
UNKNOWN_RGB: Final = (70, 70, 70)


# --- decimation (pure functions) -----------------------------------------------------------


def bin_keys(t_s: np.ndarray, bin_s: float) -> np.ndarray:
    """Bin number of each time, floor(t_s / bin_s), int64; shape of t_s."""
    return np.floor(np.asarray(t_s, dtype=np.float64) / bin_s).astype(np.int64)


def minmax_pairs(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of each run of equal keys, per channel, in the order they occurred.

    keys: (n,) int, non-decreasing. values: (n, c). Returns the distinct keys (k,) and pairs
    (k, c, 2): pairs[i, j] is (min, max) of channel j over key i's rows if the (first) minimum
    came no later than the (first) maximum, else (max, min), so a line through the points keeps
    the signal's shape. NaNs are ignored; a channel that is all NaN in a bin gives NaN.
    """
    keys = np.asarray(keys)
    values = np.asarray(values, dtype=np.float64)
    n = keys.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, values.shape[1], 2))
    starts = np.flatnonzero(np.diff(keys)) + 1
    starts = np.insert(starts, 0, 0)
    counts = np.diff(np.append(starts, n)).astype(np.intp)
    lo = np.fmin.reduceat(values, starts, axis=0)
    hi = np.fmax.reduceat(values, starts, axis=0)
    # First row of each bin that holds its min (max); n where none does (all NaN).
    rows = np.arange(n)[:, None]
    i_lo = np.minimum.reduceat(
        np.where(values == np.repeat(lo, counts, axis=0), rows, n), starts, axis=0
    )
    i_hi = np.minimum.reduceat(
        np.where(values == np.repeat(hi, counts, axis=0), rows, n), starts, axis=0
    )
    lo_first = i_lo <= i_hi
    pairs = np.empty((len(starts), values.shape[1], 2))
    pairs[:, :, 0] = np.where(lo_first, lo, hi)
    pairs[:, :, 1] = np.where(lo_first, hi, lo)
    return keys[starts].astype(np.int64), pairs


def pairs_to_points(
    keys: np.ndarray, pairs: np.ndarray, bin_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Plot points of bins: x (2k,) at each bin's start and middle, s; y (2k, c)."""
    x = np.empty(2 * len(keys))
    x[0::2] = keys * bin_s
    x[1::2] = (keys + 0.5) * bin_s
    y = np.empty((2 * len(keys), pairs.shape[1]))
    y[0::2] = pairs[:, :, 0]
    y[1::2] = pairs[:, :, 1]
    return x, y


def merge_bins(keys: np.ndarray, pairs: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Bins `factor` times wider (keys // factor): min of the mins, max of the maxes, in order.

    The min/max of a union is the min/max of the parts, so this equals binning the original
    records directly with key // factor.
    """
    if factor == 1:
        return keys, pairs
    points = np.empty((2 * len(keys), pairs.shape[1]))
    points[0::2] = pairs[:, :, 0]
    points[1::2] = pairs[:, :, 1]
    return minmax_pairs(np.repeat(keys // factor, 2), points)


def merge_factor(window_s: float, bin_s: float = BIN_S, max_bins: int = MAX_BINS) -> int:
    """How many base bins one plotted bin spans so that a window has at most max_bins."""
    return max(1, math.ceil(round(window_s / bin_s) / max_bins))


class MinMaxBuffer:
    """The last `span_s` seconds of some channels as min/max bins of `bin_s`.

    `add` takes records in time order, in chunks of any size: all complete bins are folded
    into the ring; the newest bin stays open (its raw rows are kept) until a later record
    closes it. `window` gives the points of the last window_s seconds, the open bin included.
    Chunking does not change the result.
    """

    def __init__(self, channels: int, *, bin_s: float = BIN_S, span_s: float = SPAN_S) -> None:
        if channels < 1 or not (bin_s > 0 and span_s >= bin_s):
            raise InputError("a min/max buffer needs >= 1 channel and 0 < bin_s <= span_s")
        self.channels = channels
        self.bin_s = bin_s
        self.capacity = int(round(span_s / bin_s))
        # Twice the capacity, so appending is amortised O(1) and a read is one slice.
        self._keys = np.zeros(2 * self.capacity, np.int64)
        self._pairs = np.zeros((2 * self.capacity, channels, 2))
        self._start = 0
        self._end = 0
        self._tail_t = np.zeros(0)
        self._tail_v = np.zeros((0, channels))
        self.last_t_s = -math.inf

    def clear(self) -> None:
        self._start = self._end = 0
        self._tail_t = np.zeros(0)
        self._tail_v = np.zeros((0, self.channels))
        self.last_t_s = -math.inf

    def __len__(self) -> int:
        """Closed bins held."""
        return self._end - self._start

    def add(self, t_s: np.ndarray, values: np.ndarray) -> None:
        """Append records: t_s (n,) non-decreasing, s; values (n, channels).

        A time earlier than the last one means a new controller clock: the buffer starts over.
        """
        if len(t_s) == 0:
            return
        if t_s[0] < self.last_t_s:
            self.clear()
        t = np.concatenate((self._tail_t, t_s))
        v = np.concatenate((self._tail_v, values))
        keys = bin_keys(t, self.bin_s)
        n_closed = int(np.searchsorted(keys, keys[-1], side="left"))
        if n_closed:
            self._append(*minmax_pairs(keys[:n_closed], v[:n_closed]))
        self._tail_t, self._tail_v = t[n_closed:], v[n_closed:]
        self.last_t_s = float(t[-1])

    def _append(self, keys: np.ndarray, pairs: np.ndarray) -> None:
        cap = self.capacity
        if len(keys) > cap:
            keys, pairs = keys[-cap:], pairs[-cap:]
        m = len(keys)
        if self._end + m > len(self._keys):
            keep = min(self._end - self._start, cap - m)
            src = slice(self._end - keep, self._end)
            self._keys[:keep] = self._keys[src]
            self._pairs[:keep] = self._pairs[src]
            self._start, self._end = 0, keep
        self._keys[self._end : self._end + m] = keys
        self._pairs[self._end : self._end + m] = pairs
        self._end += m
        oldest = keys[-1] - cap + 1  # by time, not count: gaps (lost records) age out too
        held = self._keys[self._start : self._end]
        self._start += int(np.searchsorted(held, oldest, side="left"))

    def bins(self) -> tuple[np.ndarray, np.ndarray]:
        """All bins held, the open one last: keys (k,), pairs (k, channels, 2) (copies)."""
        keys = self._keys[self._start : self._end]
        pairs = self._pairs[self._start : self._end]
        if len(self._tail_t):
            k, p = minmax_pairs(bin_keys(self._tail_t, self.bin_s), self._tail_v)
            return np.concatenate((keys, k)), np.concatenate((pairs, p))
        return keys.copy(), pairs.copy()

    def window(self, window_s: float, max_bins: int = MAX_BINS) -> tuple[np.ndarray, np.ndarray]:
        """Points of the last window_s seconds: x (2k,), s; y (2k, channels); k <= max_bins + 1.

        Bins are `merge_factor(window_s)` base bins wide and aligned to multiples of that
        width; the window ends with the newest (open) bin.
        """
        keys, pairs = self.bins()
        factor = merge_factor(window_s, self.bin_s, max_bins)
        if len(keys) == 0:
            return np.zeros(0), np.zeros((0, self.channels))
        wide = keys // factor
        n_wide = max(1, int(round(window_s / self.bin_s)) // factor)
        first = int(np.searchsorted(wide, wide[-1] - n_wide + 1, side="left"))
        merged_keys, merged = merge_bins(keys[first:], pairs[first:], factor)
        return pairs_to_points(merged_keys, merged, self.bin_s * factor)


# --- what is plotted --------------------------------------------------------------------------


@dataclass(frozen=True)
class Channel:
    """One plotted signal: a record field times `scale` (display units), or the target."""

    key: str
    label: str
    field: str | None  # record field; None: the trial's target depth (from the status)
    scale: float = 1.0


CHANNELS: Final = (
    Channel("f_h", "F_h (N)", "f_h_n"),
    Channel("f_int", "F_int (N)", "f_int_n"),
    Channel("v", "v (mm/s)", "v_mps", 1e3),
    Channel("v_ref", "v_ref (mm/s)", "v_ref_mps", 1e3),
    Channel("p_idle", "p Idle", "p_idle"),
    Channel("p_driving", "p Driving", "p_driving"),
    Channel("p_contact", "p Contact", "p_contact"),
    Channel("raw_label", "raw label", "raw_label"),
    Channel("label", "label", "label"),
    Channel("b", "b (N s/m)", "b_nspm"),
    Channel("alpha", "alpha", "alpha"),
    Channel("depth", "depth (mm)", "depth_m", 1e3),
    Channel("target", "target (mm)", None, 1e3),
)
COLUMN: Final = {c.key: i for i, c in enumerate(CHANNELS)}


def columns(records: np.ndarray, target_depth_m: float) -> np.ndarray:
    """The plotted channels of RECORD_DTYPE records, in display units: (n, len(CHANNELS)).

    The target column is target_depth_m (mm) on rows of a running trial (homing to
    retracted), NaN elsewhere.
    """
    out = np.empty((len(records), len(CHANNELS)))
    for i, ch in enumerate(CHANNELS):
        if ch.field is not None:
            out[:, i] = records[ch.field]
            if ch.scale != 1.0:
                out[:, i] *= ch.scale
    phase = records["phase"]
    running = (phase >= PHASE.HOMING) & (phase <= PHASE.RETRACTED)
    out[:, COLUMN["target"]] = np.where(running, target_depth_m * 1e3, np.nan)
    return out


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


@dataclass(frozen=True)
class PlotSpec:
    """One uPlot plot: its channels and their uPlot series, scales and axes options."""

    key: str
    title: str
    channels: tuple[str, ...]
    series: tuple[dict[str, Any], ...]
    scales: dict[str, Any] = field(default_factory=dict)
    axes: tuple[dict[str, Any], ...] | None = None


_IDLE, _DRIVING, _CONTACT = (_hex(SUBTASK_RGB[i]) for i in range(3))
FORCE_COLORS: Final = {"f_h": "#1f6feb", "f_int": "#2da44e"}
"""F_h and F_int as the console draws them (SIGNAL_COLORS in ui/console-plot.js)."""
PLOTS: Final = (
    PlotSpec(
        "forces",
        "Forces (N)",
        ("f_h", "f_int"),
        (
            {"label": "F_h", "stroke": FORCE_COLORS["f_h"], "width": 1.5},
            {"label": "F_int", "stroke": FORCE_COLORS["f_int"], "width": 1.5},
        ),
    ),
    PlotSpec(
        "velocity",
        "Velocity (mm/s)",
        ("v", "v_ref"),
        (
            {"label": "v", "stroke": "#1f77b4", "width": 1.5},
            {"label": "v_ref", "stroke": "#9467bd", "width": 1, "dash": (4, 3)},
        ),
    ),
    PlotSpec(
        "subtask",
        "Class probabilities and labels",
        ("p_idle", "p_driving", "p_contact", "raw_label", "label"),
        (
            {"label": "p Idle", "stroke": _IDLE, "width": 1, "scale": "p"},
            {"label": "p Driving", "stroke": _DRIVING, "width": 1, "scale": "p"},
            {"label": "p Contact", "stroke": _CONTACT, "width": 1, "scale": "p"},
            {
                "label": "raw label",
                "stroke": "#bbbbbb",
                "width": 1,
                "scale": "label",
                "dash": (3, 3),
            },
            {"label": "label", "stroke": "#000000", "width": 2, "scale": "label"},
        ),
        scales={"p": {"range": (0.0, 1.05)}, "label": {"range": (-1.3, 2.3)}},
        axes=(
            {},
            {"scale": "p"},
            {
                "scale": "label",
                "side": 1,
                "splits": (-1, 0, 1, 2),
                "values": ("?", "Idle", "Driv", "Cont"),
                "grid": {"show": False},
            },
        ),
    ),
    PlotSpec(
        "adaptation",
        "Damping b (N s/m) and order alpha",
        ("b", "alpha"),
        (
            {"label": "b", "stroke": "#8c564b", "width": 1.5, "scale": "b"},
            {"label": "alpha", "stroke": "#e377c2", "width": 1.5, "scale": "alpha"},
        ),
        scales={"b": {"auto": True}, "alpha": {"auto": True}},
        axes=({}, {"scale": "b"}, {"scale": "alpha", "side": 1, "grid": {"show": False}}),
    ),
    PlotSpec(
        "depth",
        "Depth against the target (mm)",
        ("depth", "target"),
        (
            {"label": "depth", "stroke": "#17becf", "width": 1.5},
            {"label": "target", "stroke": "#d62728", "width": 1, "dash": (6, 4)},
        ),
    ),
)


# --- the panel ------------------------------------------------------------------------------


def panel_markdown(
    status: Mapping[str, Any] | None,
    newest: np.void | None,
    online: bool,
    reason: str = "",
) -> str:
    """The panel's state text: controller, trial, condition, phase, subtask, depth, loop.

    The newest record (if any) gives trial, phase, labels and depth (it is at most one tick
    old); the status document gives the condition, target and loop statistics.
    """
    st = dict(status or {})
    lines: list[str] = []
    if online:
        rate = st.get("rate_hz")
        lines.append(
            "**Controller** online"
            + (f" · {rate:g} Hz" if isinstance(rate, int | float) else "")
            + (f" · {st['state']}" if st.get("state") not in (None, "running") else "")
        )
    else:
        lines.append(f"**Controller offline**: {reason or 'no stream'}")
    trial = int(newest["trial_id"]) if newest is not None else st.get("trial_id", 0)
    code = int(newest["phase"]) if newest is not None else None
    phase = st.get("phase", "?") if code is None else phase_label(code) or f"phase {code}"
    cond = st.get("condition", "?")
    lines.append(f"**Trial** {trial or '-'} · **Condition** {cond} · **Phase** {phase}")
    desc = (st.get("condition_snapshot") or {}).get("description")
    if desc:
        lines.append(f"*{desc}*")
    if newest is not None:
        target = st.get("target_depth_m")
        depth = float(newest["depth_m"]) * 1e3
        tgt = f" / {target * 1e3:.1f}" if isinstance(target, int | float) else ""
        lines.append(
            f"**Subtask** {subtask_name(int(newest['label']))} "
            f"(raw {subtask_name(int(newest['raw_label']))}) · "
            f"**Depth** {depth:.1f}{tgt} mm · x {float(newest['x_m']) * 1e3:.1f} mm"
        )
    safety = st.get("safety") or {}
    if safety.get("latched"):
        flags = ", ".join(safety.get("flags") or []) or str(safety["latched"])
        lines.append(f"**Safety stop latched**: {flags} ({safety.get('reason') or ''})")
    loop = st.get("loop") or {}
    if "compute_p50_us" in loop:
        lines.append(
            f"**Loop** compute p50 {loop['compute_p50_us']:.0f} µs, "
            f"p99 {loop['compute_p99_us']:.0f} µs · missed "
            f"{100 * float(loop.get('missed_fraction', 0.0)):.2f} %"
        )
    return "  \n".join(lines)


def event_line(ev: np.void) -> str:
    """One event for the panel: controller time, kind, what."""
    kind = int(ev["kind"])
    code = int(ev["code"])
    text = decode_text(bytes(ev["text"]))
    if kind == EventKind.PHASE:
        what = f"phase → {text or phase_label(code) or f'phase {code}'}"
    elif kind == EventKind.LABEL:
        what = f"label → {subtask_name(code)}"
    else:
        name = EventKind(kind).name.lower() if kind in EventKind._value2member_map_ else "event"
        what = f"{name}: {text}" if text else name
    return f"`{float(ev['t_s']):8.2f} s` trial {int(ev['trial_id'])} · {what}"


# --- the live view ----------------------------------------------------------------------------


def _no_data(window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """What an empty plot shows: two points, NaN values, spanning the window.

    Never empty arrays: viser's chart keeps its x range relative to the data's, and an empty
    first push (min +inf, max -inf) leaves that range NaN, so the x axis never follows again.
    """
    return np.array([0.0, float(window_s)]), np.full((2, len(CHANNELS)), np.nan)


def _check_host(host: str) -> None:
    """Refuse an address this machine cannot listen on (viser would wait for it forever)."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host or None, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        with socket.socket(family, kind, proto) as s:
            s.bind(addr)
    except OSError as exc:
        raise InputError(f"the live view cannot listen on {host!r}: {exc}") from None


@dataclass
class _Scene:
    """Handles of the 3-D scene and what they show now (to send changes only)."""

    drill: Any
    body: Any
    tag: Any
    workpiece: Any
    hole: Any
    surface_x_m: float
    x_m: float = math.nan
    label: int = -2
    hole_trial: int = -1
    hole_depth_m: float = 0.0


WORKPIECE_M: Final = (0.04, 0.20, 0.20)  # thickness along X, width, height
BIT_RADIUS_M: Final = 0.004
BIT_LENGTH_M: Final = 0.06
_TO_X: Final = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # cylinder z -> X


class LiveView:
    """A viser server showing the controller's stream of one data directory.

    host/port: where viser listens (no authentication: keep it on the server's host, loopback
    by default); port 0 picks a free one, and a taken port makes viser use the next free one
    (`url` tells which). surface_x_m: where to draw the workpiece before the first Contact
    (afterwards it follows the measured surface, x - depth); default 0.20 m, the simulated
    plant's. All GUI controls (window, pause, clear) are shared by every viewer.
    """

    def __init__(
        self,
        data_dir: str | Path,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        update_hz: float = UPDATE_HZ,
        surface_x_m: float = 0.20,
        label: str = "phrilab live view",
    ) -> None:
        if not (1.0 <= update_hz <= 60.0):
            raise InputError(f"live view update rate must be 1-60 Hz, got {update_hz}")
        if not (0 <= port <= 65535):
            raise InputError(f"live view port must be 0-65535, got {port}")
        self.data_dir = Path(data_dir)
        self.host = host
        self.port = port
        self.update_hz = float(update_hz)
        self.label = label
        self._surface_default = float(surface_x_m)
        self._follower = StreamFollower(stream_name(self.data_dir))
        self._buffer = MinMaxBuffer(len(CHANNELS))
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()  # start/stop
        # Set by the GUI callbacks (viser's threads) and the API; read by the feed thread.
        self._window_s: float = WINDOW_DEFAULT_S
        self._paused = False
        self._clear_pending = False
        self._dirty = True  # plots need a push even without new records
        # Feed state (the feed thread only).
        self._status: dict[str, Any] | None = None
        self._newest: np.void | None = None
        self._t_origin_s = 0.0  # controller time of the newest trial's arm (0: none yet), s
        self._origin_trial = 0
        self._events: deque[str] = deque(maxlen=EVENTS_SHOWN)
        self._plots: dict[str, Any] = {}
        self._gui_window: Any = None
        self._gui_pause: Any = None
        self._panel: Any = None
        self._events_md: Any = None
        self._scene: _Scene | None = None
        self._panel_text = ""
        self._panel_key: Any = None
        self._panel_t = -math.inf
        self._online = False
        self.pushes = 0
        self.skipped_ticks = 0
        self.records = 0
        self.lost = 0
        self.torn = 0
        self.errors = 0
        self.last_error = ""

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the viser server (blocks until it listens) and the feed thread."""
        with self._lock:
            if self._server is not None:
                return
            _check_host(self.host)
            import viser  # slow import, only when a live view runs

            class _Server(viser.ViserServer):
                def request_share_url(self, verbose: bool = True) -> str | None:
                    return None  # a share link would open a public tunnel to the station

            # viser prints a banner on stdout; the caller prints the URL instead. Its websockets
            # server logs "server listening on HOST:PORT" (read as the HTTP address) and a line
            # per connection: warnings only.
            for name in ("websockets", "websockets.server"):
                logging.getLogger(name).setLevel(logging.WARNING)
            with contextlib.redirect_stdout(io.StringIO()):
                server = _Server(host=self.host, port=self.port, label=self.label, verbose=False)
            self._server = server
            try:
                self._build(server)
            except BaseException:
                self._stop_server()
                raise
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="liveview-feed", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the feed thread, then the viser server (idempotent)."""
        with self._lock:
            self._stop.set()
            if self._thread is not None:
                self._thread.join(timeout=5.0)
                self._thread = None
            self._stop_server()
            self._follower.close()
            self._online = False

    def _stop_server(self) -> None:
        if self._server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self._server.stop()
            self._server = None

    def __enter__(self) -> LiveView:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._server is not None

    @property
    def port_bound(self) -> int | None:
        """The port viser listens on once started (None before)."""
        return self._server.get_port() if self._server is not None else None

    @property
    def url(self) -> str:
        """The address to open: http://HOST:PORT, with the port viser bound once started."""
        port = self._server.get_port() if self._server is not None else self.port
        host = self.host
        if host in ("", "0.0.0.0", "::"):
            host = socket.gethostname()
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{port}"

    # --- controls (also from the server or a test) ---------------------------------------------
    @property
    def window_s(self) -> float:
        return self._window_s

    def set_window(self, seconds: float) -> None:
        """Plot window length, 5-30 s of controller time."""
        if not (WINDOW_MIN_S <= seconds <= WINDOW_MAX_S):
            raise InputError(f"window must be {WINDOW_MIN_S}-{WINDOW_MAX_S} s, got {seconds}")
        self._window_s = float(seconds)
        self._dirty = True
        if self._server is not None:
            self._gui_window.value = seconds

    @property
    def paused(self) -> bool:
        return self._paused

    def set_paused(self, paused: bool) -> None:
        """Freeze the plots (the buffer keeps filling; the scene and panel stay live)."""
        self._paused = bool(paused)
        self._dirty = True
        if self._server is not None:
            self._gui_pause.value = self._paused

    def clear(self) -> None:
        """Empty the plots; they fill again from the next records."""
        self._clear_pending = True

    # --- what the server holds (the console, tests) ------------------------------------------
    def plot_data(self, key: str) -> tuple[np.ndarray, ...]:
        """The data the viser server holds for plot `key` (PLOTS): (x, series...)."""
        if key not in self._plots:
            raise InputError(f"no plot {key!r} (plots: {', '.join(p.key for p in PLOTS)})")
        return tuple(self._plots[key].data)

    @property
    def panel_text(self) -> str:
        """The panel's state text (markdown) as last sent."""
        return self._panel_text

    @property
    def online(self) -> bool:
        """Whether the controller was online at the last tick (the reader is the feed's own)."""
        return self._online

    def stats(self) -> dict[str, Any]:
        """Counters of the feed: pushes, skipped ticks, records, lost/torn, attaches, clients."""
        clients = len(self._server.get_clients()) if self._server is not None else 0
        return {
            "url": self.url,
            "update_hz": self.update_hz,
            "pushes": self.pushes,
            "skipped_ticks": self.skipped_ticks,
            "records": self.records,
            "lost": self.lost,
            "torn": self.torn,
            "attaches": self._follower.attaches,
            "online": self.online,
            "clients": clients,
            "errors": self.errors,
            "last_error": self.last_error,
        }

    # --- building the page ---------------------------------------------------------------------
    def _build(self, server: viser.ViserServer) -> None:
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        self._panel = gui.add_markdown("**Controller offline**: starting")
        with gui.add_folder("Plots"):
            self._gui_window = gui.add_slider(
                "Window (s)",
                min=WINDOW_MIN_S,
                max=WINDOW_MAX_S,
                step=5,
                initial_value=WINDOW_DEFAULT_S,
            )
            self._gui_pause = gui.add_checkbox("Pause", False)
            clear = gui.add_button("Clear")

        @self._gui_window.on_update
        def _(_: Any) -> None:
            self._window_s = float(self._gui_window.value)
            self._dirty = True

        @self._gui_pause.on_update
        def _(_: Any) -> None:
            self._paused = bool(self._gui_pause.value)
            self._dirty = True

        @clear.on_click
        def _(_: Any) -> None:
            self._clear_pending = True

        x, y = _no_data(self._window_s)
        for spec in PLOTS:
            self._plots[spec.key] = gui.add_uplot(
                data=(x, *(y[:, 0] for _ in spec.channels)),
                series=({"label": "t since arm (s)"}, *spec.series),  # type: ignore[arg-type]
                title=spec.title,
                scales={"x": {"time": False}, **spec.scales},
                axes=spec.axes,  # type: ignore[arg-type]
                legend={"show": True, "live": True},
                aspect=PLOT_ASPECT,
            )
        with gui.add_folder("Events", expand_by_default=False):
            self._events_md = gui.add_markdown("(none yet)")
        self._scene = self._build_scene(server)

    def _build_scene(self, server: viser.ViserServer) -> _Scene:
        scene = server.scene
        # No environment map: in a browser without a GPU it alone costs ~0.4 of a core, idle.
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=False)
        scene.add_light_hemisphere(
            "/sky", sky_color=(255, 255, 255), ground_color=(110, 110, 120), intensity=1.6
        )
        surface = self._surface_default
        server.initial_camera.position = (surface - 0.10, -0.34, 0.15)
        server.initial_camera.look_at = (surface - 0.03, 0.0, -0.01)
        scene.add_grid(
            "/floor",
            width=0.8,
            height=0.6,
            cell_size=0.05,
            section_size=0.1,
            position=(surface - 0.15, 0.0, -WORKPIECE_M[2] / 2),
        )
        workpiece = scene.add_box(
            "/workpiece",
            color=(196, 154, 108),
            dimensions=WORKPIECE_M,
            opacity=0.55,
            position=(surface + WORKPIECE_M[0] / 2, 0.0, 0.0),
        )
        hole = scene.add_cylinder(
            "/hole",
            radius=BIT_RADIUS_M * 1.15,
            height=0.001,
            color=(45, 30, 15),
            wxyz=_TO_X,
            position=(surface, 0.0, 0.0),
            visible=False,
        )
        drill = scene.add_frame("/drill", show_axes=False, position=(0.0, 0.0, 0.0))
        scene.add_cylinder(
            "/drill/bit",
            radius=BIT_RADIUS_M,
            height=BIT_LENGTH_M,
            color=(180, 180, 190),
            wxyz=_TO_X,
            position=(-BIT_LENGTH_M / 2, 0.0, 0.0),
        )
        body = scene.add_box(
            "/drill/body",
            color=UNKNOWN_RGB,
            dimensions=(0.12, 0.05, 0.07),
            position=(-BIT_LENGTH_M - 0.06, 0.0, 0.0),
        )
        tag = scene.add_label(
            "/drill/tag",
            "unknown",
            position=(-BIT_LENGTH_M - 0.06, 0.0, 0.05),
            anchor="bottom-center",
        )
        return _Scene(drill, body, tag, workpiece, hole, surface)

    # --- the feed ------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.update_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            late = int((now - next_t) // period)  # whole ticks missed: skipped, not caught up
            self.skipped_ticks += late
            next_t += (late + 1) * period
            try:
                self._tick(now)
            except Exception as exc:  # the view must outlive any one bad tick
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("live view tick failed")

    def _tick(self, now: float) -> None:
        follower = self._follower
        if follower.poll(now).attached:  # a new controller: a new clock, so start over
            self._status = None
            self._buffer.clear()
            self._events.clear()
            self._newest = None
            self._t_origin_s, self._origin_trial = 0.0, 0
            self._dirty = True
        reader = follower.reader
        new = 0
        if reader is not None:
            try:
                self._status = reader.status(timeout_s=0.005) or self._status
            except StreamError:
                pass  # mid-update by a writer that died: keep the last one
            chunk = reader.read()
            self.lost += chunk.lost
            self.torn += chunk.torn
            recs = chunk.records
            new = len(recs)
            if new:
                self.records += new
                target = float((self._status or {}).get("target_depth_m") or math.nan)
                self._buffer.add(recs["t_s"], columns(recs, target))
                self._follow_arm(recs)
                self._newest = recs[-1]
                self._follow_scene(recs)
            events = reader.read_events().records
            for ev in events[-EVENTS_SHOWN:]:
                self._events.appendleft(event_line(ev))
            if len(events):
                self._events_md.content = "  \n".join(self._events)
        if self._clear_pending:
            self._clear_pending = False
            self._buffer.clear()
            self._dirty = True
        if not self._paused and (new or self._dirty):
            self._push_plots()
        self._online = follower.online
        self._update_panel(now, self._online, follower.reason)

    def _follow_arm(self, recs: np.ndarray) -> None:
        """A new trial in the records moves the plots' time origin to its arm (as Review)."""
        ids = recs["trial_id"]
        new = np.flatnonzero((ids != 0) & (ids != self._origin_trial))
        if new.size:
            trial = int(ids[new[-1]])
            start = int(np.flatnonzero(ids == trial)[0])
            self._origin_trial = trial
            self._t_origin_s = float(recs["t_s"][start])
            self._dirty = True

    @property
    def time_origin_s(self) -> float:
        """Controller time the plots' x axis counts from (the newest trial's arm), s."""
        return self._t_origin_s

    def _push_plots(self) -> None:
        assert self._server is not None
        x, y = self._buffer.window(self._window_s)
        if len(x) == 0:
            x, y = _no_data(self._window_s)
        else:
            x = x - self._t_origin_s
        with self._server.atomic():  # one client window gets all five plots
            for spec in PLOTS:
                cols = [y[:, COLUMN[c]] for c in spec.channels]
                self._plots[spec.key].data = (x, *cols)
        self._dirty = False
        self.pushes += 1

    def _follow_scene(self, recs: np.ndarray) -> None:
        sc = self._scene
        assert sc is not None
        last = recs[-1]
        x = float(last["x_m"])
        if not abs(x - sc.x_m) < DRILL_STEP_M:  # each change is a render in every browser
            sc.x_m = x
            sc.drill.position = (x, 0.0, 0.0)
        # No trial running (none yet, or it finished): the drill is idle, whatever the
        # processor's last label was.
        running = int(last["trial_id"]) != 0 and TrialPhase(int(last["phase"])).running
        label = int(last["label"]) if running else IDLE
        if label != sc.label:
            sc.label = label
            sc.body.color = SUBTASK_RGB.get(label, UNKNOWN_RGB)
            sc.tag.text = subtask_name(label)
        # The surface is where the bit went in (x - depth); the hole is this trial's deepest.
        inside = recs["depth_m"] > 0
        if inside.any():
            r = recs[inside][-1]
            surface = float(r["x_m"] - r["depth_m"])
            if abs(surface - sc.surface_x_m) > 0.0005:
                sc.surface_x_m = surface
                sc.workpiece.position = (surface + WORKPIECE_M[0] / 2, 0.0, 0.0)
        trial = int(last["trial_id"])
        if trial != sc.hole_trial:  # a new trial drills a new hole
            sc.hole_trial = trial
            sc.hole_depth_m = 0.0
            sc.hole.visible = False
        deepest = float(recs["depth_m"][recs["trial_id"] == trial].max())
        if deepest > sc.hole_depth_m + 1e-5:
            sc.hole_depth_m = deepest
            sc.hole.height = deepest
            sc.hole.position = (sc.surface_x_m + deepest / 2, 0.0, 0.0)
            sc.hole.visible = True

    def _update_panel(self, now: float, online: bool, reason: str) -> None:
        """At PANEL_PERIOD_S, or at once when the controller, trial, phase or label change."""
        rec = self._newest
        key = (
            online,
            reason,
            None if rec is None else (int(rec["trial_id"]), int(rec["phase"]), int(rec["label"])),
        )
        if key == self._panel_key and now - self._panel_t < PANEL_PERIOD_S:
            return
        self._panel_key, self._panel_t = key, now
        text = panel_markdown(self._status, rec, online, reason)
        if text != self._panel_text:
            self._panel_text = text
            self._panel.content = text
