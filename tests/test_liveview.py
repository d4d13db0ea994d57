"""The live view (server/liveview.py): decimation and buffer logic against an independent
oracle (plain-Python min/max per bin), and the feed against a real controller process:
the plots the viser server holds match the stream's records, the panel follows the trial,
the push rate, and reattaching after the controller restarts."""

from __future__ import annotations

import contextlib
import math
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import controller_process, wait_for

from controller.channel import ChannelClient
from controller.conditions import library
from controller.stream import StreamReader, stream_name
from controller.wire import RECORD_DTYPE, TrialPhase, empty_records
from server.liveview import (
    BIN_S,
    CHANNELS,
    COLUMN,
    FORCE_COLORS,
    MAX_BINS,
    PLOTS,
    LiveView,
    MinMaxBuffer,
    columns,
    merge_bins,
    merge_factor,
    minmax_pairs,
    pairs_to_points,
    panel_markdown,
)

C3 = library()["C3"].to_dict()


# --- the oracle: plain Python, one bin at a time ----------------------------------------------


def oracle_pairs(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of each run of equal keys per channel, ordered by first occurrence."""
    out_keys: list[int] = []
    out: list[list[tuple[float, float]]] = []
    i = 0
    n = len(keys)
    while i < n:
        j = i
        while j < n and keys[j] == keys[i]:
            j += 1
        row = []
        for col in values[i:j].T.tolist():
            finite = [(k, v) for k, v in enumerate(col) if not math.isnan(v)]
            if not finite:
                row.append((math.nan, math.nan))
                continue
            lo = min(v for _, v in finite)
            hi = max(v for _, v in finite)
            i_lo = next(k for k, v in finite if v == lo)
            i_hi = next(k for k, v in finite if v == hi)
            row.append((lo, hi) if i_lo <= i_hi else (hi, lo))
        out_keys.append(int(keys[i]))
        out.append(row)
        i = j
    return np.array(out_keys, np.int64), np.array(out, dtype=np.float64).reshape(
        len(out_keys), values.shape[1], 2
    )


def oracle_window(
    t: np.ndarray, values: np.ndarray, window_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The points a window should show, binned straight from the records."""
    factor = merge_factor(window_s)
    wide = np.floor(t / BIN_S).astype(np.int64) // factor
    n_wide = int(round(window_s / BIN_S)) // factor
    sel = wide >= wide[-1] - n_wide + 1
    keys, pairs = oracle_pairs(wide[sel], values[sel])
    width = BIN_S * factor
    x = np.ravel(np.column_stack((keys * width, (keys + 0.5) * width)))
    y = pairs.transpose(0, 2, 1).reshape(-1, values.shape[1])
    return x, y


def signals(n: int, seed: int, rate_hz: float = 500.0, t0: float = 0.0) -> tuple[Any, Any]:
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate_hz
    v = np.column_stack(
        (
            np.sin(t * 7.0) + 0.1 * rng.normal(size=n),  # smooth with noise
            rng.integers(-1, 3, size=n).astype(float),  # labels
            np.cumsum(rng.normal(size=n)),  # random walk
        )
    )
    return t, v


# --- pure functions -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "n_keys", "nan_fraction", "seed"),
    [
        (1, 1, 0.0, 0),
        (17, 3, 0.0, 1),
        (500, 40, 0.1, 2),
        (2000, 2000, 0.0, 3),
        (300, 5, 0.6, 4),
        (64, 1, 0.0, 5),
    ],
)
def test_minmax_pairs_matches_the_oracle(
    n: int, n_keys: int, nan_fraction: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    keys = np.sort(rng.choice(np.arange(-5, 3 * n_keys), size=n))
    values = rng.normal(size=(n, 4))
    values[:, 3] = np.round(values[:, 3])  # many ties
    values[rng.random((n, 4)) < nan_fraction] = np.nan
    if n >= 17:
        values[keys == keys[0], 2] = np.nan  # one channel all NaN in one bin
    got_keys, got = minmax_pairs(keys, values)
    want_keys, want = oracle_pairs(keys, values)
    np.testing.assert_array_equal(got_keys, want_keys)
    np.testing.assert_array_equal(got, want)  # NaN == NaN here


def test_pairs_follow_the_signal_order() -> None:
    keys = np.array([0, 0, 0, 1, 1, 1, 2])
    values = np.array([[1.0], [2.0], [3.0], [3.0], [2.0], [1.0], [5.0]])
    k, pairs = minmax_pairs(keys, values)
    assert k.tolist() == [0, 1, 2]
    assert pairs[:, 0].tolist() == [[1.0, 3.0], [3.0, 1.0], [5.0, 5.0]]  # rising, falling, one
    x, y = pairs_to_points(k, pairs, 0.5)
    assert x.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0, 1.25]
    assert y[:, 0].tolist() == [1.0, 3.0, 3.0, 1.0, 5.0, 5.0]


def test_merged_bins_equal_binning_the_records_directly() -> None:
    t, v = signals(3000, 7)
    keys = np.floor(t / BIN_S).astype(np.int64)
    base_keys, base = minmax_pairs(keys, v)
    for factor in (2, 3, 6):
        got_keys, got = merge_bins(base_keys, base, factor)
        want_keys, want = oracle_pairs(keys // factor, v)
        np.testing.assert_array_equal(got_keys, want_keys)
        np.testing.assert_array_equal(got, want)


def test_merge_factor_keeps_every_window_within_the_budget() -> None:
    assert [merge_factor(w) for w in (5, 10, 15, 20, 25, 30)] == [1, 2, 3, 4, 5, 6]
    for w in range(5, 31):
        assert round(w / BIN_S) / merge_factor(w) <= MAX_BINS


# --- the rolling buffer -----------------------------------------------------------------------


@pytest.mark.parametrize("window_s", [5, 10, 30])
def test_buffer_in_chunks_equals_the_oracle(window_s: float) -> None:
    t, v = signals(20000, 11, rate_hz=500.0, t0=3.3)  # 40 s: the buffer has to drop the oldest
    buf = MinMaxBuffer(v.shape[1])
    rng = np.random.default_rng(5)
    i = 0
    while i < len(t):
        n = int(rng.integers(1, 90))
        buf.add(t[i : i + n], v[i : i + n])
        i += n
    x, y = buf.window(window_s)
    want_x, want_y = oracle_window(t, v, window_s)
    np.testing.assert_allclose(x, want_x, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(y, want_y)
    assert len(x) <= 2 * (MAX_BINS + 1)
    assert len(buf) <= buf.capacity


def test_a_one_sample_spike_stays_visible_in_the_widest_window() -> None:
    t = np.arange(30000) / 1000.0  # 30 s at 1 kHz
    v = np.zeros((len(t), 1))
    v[12345, 0] = 100.0
    v[23456, 0] = -40.0
    buf = MinMaxBuffer(1)
    for i in range(0, len(t), 40):
        buf.add(t[i : i + 40], v[i : i + 40])
    x, y = buf.window(30)
    assert len(x) <= 2 * (MAX_BINS + 1)  # 30 000 records -> at most 1002 points
    assert (y[:, 0] == 100.0).sum() == 1 and (y[:, 0] == -40.0).sum() == 1
    spike_x = x[np.argmax(y[:, 0])]
    assert 12.345 - 0.06 <= spike_x <= 12.345


def test_buffer_keeps_the_span_clears_and_starts_over_when_time_goes_back() -> None:
    buf = MinMaxBuffer(2, span_s=30.0)
    assert buf.window(10)[0].size == 0
    t, v = signals(30000, 3, rate_hz=500.0)  # 60 s
    buf.add(t, v[:, :2])
    keys, _ = buf.bins()
    assert len(buf) == buf.capacity  # 30 s of closed bins, plus the open one:
    assert keys[-1] - keys[0] == buf.capacity and keys[-1] == math.floor(t[-1] / BIN_S)
    x, _ = buf.window(5)
    assert t[-1] - 5.0 - BIN_S <= x[0] and x[-1] <= t[-1]
    t2 = np.arange(100) / 500.0  # a new controller: its clock starts again near 0
    buf.add(t2, np.ones((100, 2)))
    x, y = buf.window(30)
    assert x.min() == 0.0 and x.max() < 0.24 and np.all(y == 1.0)  # 60 ms bins
    buf.clear()
    assert len(buf) == 0 and buf.window(30)[0].size == 0


def test_columns_are_in_display_units_and_the_target_only_during_a_trial() -> None:
    rec = empty_records(3)
    rec["f_h_n"] = [1.5, 2.0, -3.0]
    rec["f_int_n"] = [4.0, 5.0, 6.0]
    rec["v_mps"] = [0.05, 0.0, -0.01]
    rec["v_ref_mps"] = [0.04, 0.0, 0.0]
    rec["depth_m"] = [0.0, 0.003, 0.005]
    rec["b_nspm"] = [300.0, 200.0, 400.0]
    rec["alpha"] = [1.0, 1.0, 0.85]
    rec["label"] = [0, 1, 2]
    rec["p_contact"] = [0.0, 0.25, 0.5]
    rec["phase"] = [TrialPhase.NONE, TrialPhase.CONTACT, TrialPhase.DONE]
    c = columns(rec, 0.005)
    assert c.shape == (3, len(CHANNELS))
    assert c[:, COLUMN["f_h"]].tolist() == [1.5, 2.0, -3.0]
    np.testing.assert_allclose(c[:, COLUMN["v"]], [50.0, 0.0, -10.0])
    np.testing.assert_allclose(c[:, COLUMN["depth"]], [0.0, 3.0, 5.0])
    assert c[:, COLUMN["label"]].tolist() == [0.0, 1.0, 2.0]
    assert c[:, COLUMN["p_contact"]].tolist() == [0.0, 0.25, 0.5]
    target = c[:, COLUMN["target"]]
    assert math.isnan(target[0]) and target[1] == pytest.approx(5.0) and math.isnan(target[2])
    assert all(ch in COLUMN for spec in PLOTS for ch in spec.channels)


def test_forces_are_drawn_in_the_consoles_colours() -> None:
    plot_js = (Path(__file__).resolve().parent.parent / "ui" / "console-plot.js").read_text()
    found = re.search(
        r"SIGNAL_COLORS = \{ f_h_n: \"(#[0-9a-f]{6})\", f_int_n: \"(#[0-9a-f]{6})\" \}", plot_js
    )
    assert found, "SIGNAL_COLORS not found in ui/console-plot.js"
    assert (FORCE_COLORS["f_h"], FORCE_COLORS["f_int"]) == found.groups()
    forces = next(spec for spec in PLOTS if spec.key == "forces")
    assert [s["stroke"] for s in forces.series] == list(found.groups())


def test_panel_text_online_and_offline() -> None:
    rec = empty_records(1)[0]
    rec["trial_id"], rec["phase"], rec["label"], rec["raw_label"] = 7, TrialPhase.CONTACT, 2, 1
    rec["depth_m"] = 0.0031
    status = {
        "rate_hz": 500.0,
        "state": "running",
        "condition": "C3",
        "target_depth_m": 0.005,
        "condition_snapshot": {"description": "Adaptive FOAC"},
        "loop": {"compute_p50_us": 120.0, "compute_p99_us": 300.0, "missed_fraction": 0.001},
        "safety": {"latched": 0},
    }
    text = panel_markdown(status, rec, online=True)
    assert "online" in text and "500 Hz" in text
    assert "**Trial** 7" in text and "**Condition** C3" in text and "**Phase** contact" in text
    assert "contact (raw driving)" in text and "3.1 / 5.0 mm" in text and "0.10 %" in text
    off = panel_markdown(status, rec, online=False, reason="no heartbeat for 1.2 s")
    assert off.startswith("**Controller offline**: no heartbeat for 1.2 s")


def test_importing_the_module_starts_nothing() -> None:
    code = (
        "import sys, threading, server.liveview; "
        "assert 'viser' not in sys.modules, 'viser imported'; "
        "assert threading.active_count() == 1"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_bad_settings_are_refused(tmp_path: Path) -> None:
    from controller.errors import InputError

    with pytest.raises(InputError, match="update rate"):
        LiveView(tmp_path, update_hz=200)
    with pytest.raises(InputError, match="cannot listen on '192.0.2.1'"):
        LiveView(tmp_path, host="192.0.2.1", port=0).start()  # TEST-NET: not this machine
    live = LiveView(tmp_path, port=0)
    with pytest.raises(InputError, match="window must be 5-30 s"):
        live.set_window(2)
    with pytest.raises(InputError, match="no plot 'nope'"):
        live.plot_data("nope")


# --- the feed, against a real controller process ------------------------------------------------


@pytest.fixture
def live(tmp_path: Path) -> Iterator[LiveView]:
    view = LiveView(tmp_path / "data", host="127.0.0.1", port=0)
    view.start()
    try:
        yield view
    finally:
        view.stop()


def _listening_addresses(port: int) -> list[str]:
    """Local addresses with a TCP socket listening on `port`, from /proc/net/tcp{,6}."""
    found = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(FileNotFoundError), open(name) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.split(":")
                if state == "0A" and int(p, 16) == port:
                    found.append(addr)
    return found


@pytest.mark.slow
def test_serves_the_page_on_the_given_host_only(live: LiveView) -> None:
    port = int(live.url.rsplit(":", 1)[1])
    assert live.url == f"http://127.0.0.1:{port}"
    with urllib.request.urlopen(live.url, timeout=10) as resp:
        assert resp.status == 200 and b"<html" in resp.read().lower()
    assert _listening_addresses(port) == ["0100007F"]  # 127.0.0.1, not 0.0.0.0
    # No controller yet: offline, and the reason names the missing stream.
    wait_for(lambda: "offline" in live.panel_text, 5.0, "the offline panel")
    assert "no stream segment" in live.panel_text and not live.online


@pytest.mark.slow
def test_plots_and_panel_follow_a_trial(tmp_path: Path, live: LiveView) -> None:
    data = tmp_path / "data"
    with controller_process(data), ChannelClient(data) as client:
        # The target line comes from the controller's status document, published every 0.1 s
        # after the heartbeat: a trial armed before the view has read one has no target in
        # its first records, which the oracle below assumes (seen on a loaded machine).
        wait_for(lambda: live.online and " Hz" in live.panel_text, 10.0, "the status document")
        live.set_window(30)
        client.request("arm", trial_id=7, condition=C3, target_depth_m=0.005)
        phases: set[str] = set()

        def finished() -> bool:
            text = live.panel_text
            for name in ("homing", "armed", "driving", "contact", "target", "retracted"):
                if f"**Phase** {name}" in text:
                    phases.add(name)
            return "**Phase** done" in text

        wait_for(finished, 30.0, "the panel to show the trial done")
        assert "**Trial** 7" in live.panel_text and "**Condition** C3" in live.panel_text
        assert "online" in live.panel_text
        assert {"driving", "contact"} <= phases, phases
        # Freeze the plots, then read what the server holds and the stream itself.
        live.set_paused(True)
        time.sleep(0.2)  # a tick already under way may still push once
        held = {spec.key: live.plot_data(spec.key) for spec in PLOTS}
        origin = live.time_origin_s
        reader = StreamReader(stream_name(data), start="oldest")
        recs = reader.read().records
        reader.close()
    assert recs.dtype == RECORD_DTYPE and recs["seq"][0] == 0  # the whole run
    # The x axis is time since the trial's arm (as in Review): its first record's clock.
    armed = recs[recs["trial_id"] == 7]
    assert origin == armed["t_s"][0]
    x = held["forces"][0] + origin
    assert len(x) > 100
    # Every bin but the newest (open while pushed) matches the records, binned by the oracle.
    want_x, want_y = oracle_window(recs["t_s"], columns(recs, 0.005), 30)
    start = int(np.searchsorted(want_x, x[0] - 1e-9))
    n = len(x) - 2
    np.testing.assert_allclose(x[:n], want_x[start : start + n], rtol=0, atol=1e-9)
    for spec in PLOTS:
        data_ = held[spec.key]
        np.testing.assert_array_equal(data_[0] + origin, x)  # all five pushed in one tick
        for j, ch in enumerate(spec.channels):
            np.testing.assert_array_equal(
                data_[1 + j][:n], want_y[start : start + n, COLUMN[ch]], err_msg=ch
            )
    # The trial's signals are there: depth to the target, the three labels, C3's adaptation.
    depth = held["depth"][1]
    assert np.nanmax(depth) >= 5.0 and np.nanmax(held["depth"][2]) == pytest.approx(5.0)
    assert set(np.unique(held["subtask"][5])) >= {0.0, 1.0, 2.0}
    assert np.nanmin(held["adaptation"][2]) == pytest.approx(0.85)
    assert {200.0, 400.0} <= set(np.round(held["adaptation"][1], 6))


@pytest.mark.slow
def test_pushes_at_least_20_per_second_and_clears(tmp_path: Path, live: LiveView) -> None:
    with controller_process(tmp_path / "data"):
        wait_for(lambda: live.online, 10.0, "the live view to attach")
        time.sleep(0.3)
        before, t0 = live.pushes, time.monotonic()
        time.sleep(2.0)
        rate = (live.pushes - before) / (time.monotonic() - t0)
        # Clear: the plots start again from the records after it.
        cleared_at = float(live.plot_data("forces")[0][-1])
        live.clear()
        start = cleared_at - 0.03  # the bin the newest record was in may be refilled
        wait_for(lambda: live.plot_data("forces")[0][0] >= start, 5.0, "cleared plots")
    assert rate >= 20.0, live.stats()
    assert live.stats()["errors"] == 0


@pytest.mark.slow
def test_reattaches_after_the_controller_restarts(tmp_path: Path, live: LiveView) -> None:
    data = tmp_path / "data"

    def newest_t() -> float:
        x, f_h, _ = live.plot_data("forces")
        return float(x[-1]) if np.isfinite(f_h).any() else -1.0  # an empty plot holds NaN

    with controller_process(data) as first:
        wait_for(lambda: live.online, 10.0, "the first attach")
        wait_for(lambda: newest_t() > 8.0, 10.0, "plots from the first controller")
        first.kill()  # kill -9: the segment stays, the heartbeat stops
        first.wait()
        last_t = newest_t()
        wait_for(lambda: "offline" in live.panel_text, 5.0, "offline after kill -9")
        assert "no heartbeat" in live.panel_text
    with controller_process(data) as second:
        wait_for(lambda: live.online and live.stats()["attaches"] == 2, 10.0, "reattach")
        assert "online" in live.panel_text
        wait_for(lambda: 0.0 < newest_t() < last_t, 10.0, "plots from the second controller")
        second.send_signal(signal.SIGTERM)  # a clean stop removes the segment
        second.wait(timeout=15)
        wait_for(lambda: "offline" in live.panel_text, 5.0, "offline after a clean stop")
    with controller_process(data):
        wait_for(lambda: live.online and live.stats()["attaches"] == 3, 10.0, "third attach")
    assert live.stats()["errors"] == 0
