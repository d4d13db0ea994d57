"""The Lab Streaming Layer outlets (server.lsl, docs/lsl.md) through real pylsl inlets.

The end-to-end test runs `phrilab serve --lsl` (its real controller process, simulated fast
participant) and a session: a trial to the end, one aborted, one stopped by the e-stop. Both
streams are resolved by their source ids, the data arrives at the nominal rate with every
cycle, and every marker carries its trial's context and lies within 10 ms of its record's
timestamp on LSL's clock. liblsl is kept on this machine (server.lsl.config.MACHINE_ONLY).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import start_session, wait_for

from controller.wire import EVENT_DTYPE, EventKind, SafetyFlag, TrialPhase, encode_text
from server.lsl import CHANNELS, MarkerMaker, TrialContext
from server.lsl.config import ENV, write_machine_only
from server.lsl.markers import MARKER_KEYS

SCALE = 2
"""The simulation's time scale: the data stream's nominal rate is 500 Hz x SCALE."""


@pytest.fixture(scope="module")
def pylsl(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """pylsl with liblsl configured machine-only (before this process's first liblsl call)."""
    cfg = write_machine_only(tmp_path_factory.mktemp("lsl"))
    before = os.environ.get(ENV)
    os.environ[ENV] = str(cfg)
    import pylsl

    yield pylsl
    if before is None:
        os.environ.pop(ENV, None)
    else:
        os.environ[ENV] = before


def test_local_clock_is_clock_monotonic(pylsl: Any) -> None:
    """LSL timestamps are the recorder's ClockMap estimates (CLOCK_MONOTONIC), unconverted."""
    for _ in range(100):
        before = time.monotonic()
        lsl = pylsl.local_clock()
        after = time.monotonic()
        assert before <= lsl <= after


def _event(kind: EventKind, code: int, seq: int, trial_id: int = 7, text: str = "") -> np.void:
    ev = np.zeros(1, dtype=EVENT_DTYPE)[0]
    ev["kind"], ev["code"], ev["seq"], ev["trial_id"] = int(kind), code, seq, trial_id
    ev["t_s"], ev["value"], ev["text"] = seq / 500, float("nan"), encode_text(text)
    return ev


def test_markers_of_a_trial_an_estop_a_reset_and_a_fault() -> None:
    maker = MarkerMaker()
    P, S = EventKind.PHASE, EventKind.SAFETY
    events = [
        _event(EventKind.COMMAND, 0, 1, text="arm"),  # commands are not markers
        _event(P, TrialPhase.HOMING, 2),
        _event(P, TrialPhase.ARMED, 3),
        _event(P, TrialPhase.DRIVING, 4),
        _event(EventKind.LABEL, 1, 4),  # labels are in the data stream
        _event(S, int(SafetyFlag.ESTOP), 5, text="operator"),
        _event(S, int(SafetyFlag.ESTOP | SafetyFlag.FORCE_LIMIT), 6),  # still latched
        _event(P, TrialPhase.FAULTED, 6, text="e-stop"),
        _event(S, 0, 9),
        _event(EventKind.FAULT, int(SafetyFlag.ROBOT_FAULT), 10, trial_id=0, text="robot"),
        _event(P, TrialPhase.ARMED, 11, trial_id=8),  # armed at home: no homing
    ]
    got = [(m.event, m.seq) for ev in events for m in maker.markers(ev)]
    assert got == [
        ("armed", 2),
        ("start_shown", 3),
        ("driving", 4),
        ("estop", 5),
        ("faulted", 6),
        ("reset", 9),
        ("fault", 10),
        ("armed", 11),
        ("start_shown", 11),
    ]
    marker = maker.markers(_event(P, TrialPhase.CONTACT, 12, trial_id=8))[0]
    doc = json.loads(marker.text_for(TrialContext("P07", 3, 2, 1, "C2")))
    assert list(doc) == list(MARKER_KEYS)
    assert doc["event"] == "contact" and doc["participant"] == "P07" and doc["trial"] == 8
    assert (doc["session"], doc["slot"], doc["condition"]) == (3, 2, "C2")
    bare = json.loads(marker.text_for(None))
    assert bare["participant"] is None and bare["condition"] is None and bare["trial"] == 8


class Collector:
    """Pulls an inlet in a thread: samples, their timestamps and when each chunk arrived."""

    def __init__(self, inlet: Any) -> None:
        self.inlet = inlet
        self.samples: list[Any] = []
        self.stamps: list[float] = []
        self.arrived: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import pylsl

        while not self._stop.is_set():
            data, stamps = self.inlet.pull_chunk(timeout=0.05, max_samples=8192)
            now = pylsl.local_clock()
            self.samples += data
            self.stamps += stamps
            self.arrived += [now] * len(stamps)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _desc_channels(info: Any) -> list[tuple[str, str]]:
    out, ch = [], info.desc().child("channels").child("channel")
    while not ch.empty():
        out.append((ch.child_value("label"), ch.child_value("unit")))
        ch = ch.next_sibling()
    return out


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_serve_lsl_streams_a_session_to_real_inlets(
    pylsl: Any, tmp_path: Path, serve_process: Callable[..., Any]
) -> None:
    station = f"lsl-test-{os.getpid()}"  # source ids unique to this test on a shared machine
    # real-time priority, as a station runs: the rate is the loop's, on a busy machine too
    extra = ["--sim-participant", "fast", "--time-scale", str(SCALE)]
    server = serve_process(extra=[*extra, "--lsl", "--station", station])
    client = server.client()
    assert f"LSL streams       phrilab, phrilab-events (source ids phrilab/{station}/data" in (
        server.output()
    )
    found = {}
    for stream in ("data", "events"):
        infos = pylsl.resolve_byprop("source_id", f"phrilab/{station}/{stream}", timeout=10)
        assert len(infos) == 1, (stream, infos, server.logs())
        found[stream] = infos[0]
    data_info, marker_info = found["data"], found["events"]
    rate = 500.0 * SCALE
    assert (data_info.name(), data_info.type()) == ("phrilab", "pHRI")
    assert data_info.nominal_srate() == rate
    assert data_info.channel_format() == pylsl.cf_float32
    assert (marker_info.name(), marker_info.type()) == ("phrilab-events", "Markers")
    assert marker_info.nominal_srate() == pylsl.IRREGULAR_RATE

    data_inlet = pylsl.StreamInlet(data_info, max_buflen=120)
    marker_inlet = pylsl.StreamInlet(marker_info, max_buflen=120)
    data_inlet.open_stream(10)
    marker_inlet.open_stream(10)
    assert _desc_channels(data_inlet.info(10)) == [(c.label, c.unit) for c in CHANNELS]
    assert _desc_channels(data_inlet.info(10))[4] == ("F_h", "N")
    data, markers = Collector(data_inlet), Collector(marker_inlet)
    wait_for(lambda: client.get("/api/controller").json()["lsl"]["consumers"]["markers"])

    session = start_session(client, ["C1", "C2", "C3"])
    slots = {t["slot"]: t["id"] for t in session["trials"]}

    def trial(slot: int) -> dict[str, Any]:
        return client.get(f"/api/trials/{slots[slot]}").json()  # type: ignore[no-any-return]

    def driving() -> bool:
        return client.get("/api/controller").json()["live"]["phase"] in ("driving", "contact")

    client.post(f"/api/trials/{slots[0]}/arm").raise_for_status()
    wait_for(lambda: trial(0)["status"] == "completed", 60, "trial 0 to complete")
    client.post(f"/api/trials/{slots[1]}/arm").raise_for_status()
    wait_for(driving, 30, "trial 1 to drive")
    client.post(f"/api/trials/{slots[1]}/abort", json={"reason": "test"}).raise_for_status()
    client.post(f"/api/trials/{slots[2]}/arm").raise_for_status()
    wait_for(driving, 30, "trial 2 to drive")
    client.post("/api/controller/estop", json={"reason": "test"}).raise_for_status()
    wait_for(lambda: trial(2)["status"] == "faulted", 30, "trial 2 to fault")
    client.post("/api/controller/reset").raise_for_status()
    wait_for(lambda: any(b'"reset"' in s[0].encode() for s in markers.samples), 10, "reset")
    time.sleep(0.2)
    data.stop()
    markers.stop()
    data_inlet.close_stream()  # before the server stops: no reconnection attempts
    marker_inlet.close_stream()

    # Data: every cycle, at the nominal rate, timestamps on this machine's clock.
    block = np.asarray(data.samples, dtype=np.float64)
    stamps = np.asarray(data.stamps)
    col = {c.label: i for i, c in enumerate(CHANNELS)}
    cycles = block[:, col["cycle"]].astype(np.int64)
    assert np.all(np.diff(cycles) == 1), "cycles missing or repeated"
    intervals = np.diff(stamps)
    assert np.median(intervals) == pytest.approx(1 / rate, rel=0.05)
    assert len(stamps) / (stamps[-1] - stamps[0]) == pytest.approx(rate, rel=0.1)
    assert np.all(intervals > 0)
    latency = np.asarray(data.arrived) - stamps
    assert np.all(latency > 0) and np.median(latency) < 0.1, np.percentile(latency, [50, 99])

    # Markers: the trials' events with their context, each at its record's time.
    docs = [json.loads(s[0]) for s in markers.samples]
    by_trial: dict[int | None, list[str]] = {}
    for d in docs:
        by_trial.setdefault(d["trial"], []).append(d["event"])
    run = ["armed", "start_shown", "driving"]
    assert by_trial[slots[0]] == [*run, "contact", "target_reached", "retracted", "done"]
    assert by_trial[slots[1]][:3] == run and by_trial[slots[1]][-1] == "aborted"
    stopped = [e for e in by_trial[slots[2]] if e != "reset"]  # the reset may carry none
    # the e-stop command's phase and safety events share a cycle, in either order
    assert stopped[:3] == run and set(stopped[-2:]) == {"estop", "faulted"}, by_trial
    assert docs[-1]["event"] == "reset", by_trial
    conditions = {t["id"]: t["condition_name"] for t in session["trials"]}
    for d in docs:
        if d["trial"] is None:  # the reset after the trial ended may carry no trial
            continue
        assert d["participant"] == "P01" and d["session"] == session["id"], d
        assert d["condition"] == conditions[d["trial"]], d
    # Each marker's record is the one of its cycle: the same time, the trial it names, and
    # for a phase change the phase it reached (the arm's homing may end within its cycle).
    marker_stamps = np.asarray(markers.stamps)
    row_of = {int(c): i for i, c in enumerate(cycles)}
    for d, stamp in zip(docs, marker_stamps, strict=True):
        row = row_of[d["seq"] % (1 << 24)]
        assert abs(stamp - stamps[row]) < 0.010, (d, stamp - stamps[row])
        if d["trial"] is not None:
            assert block[row, col["trial"]] == d["trial"], d
        if d["event"] not in ("armed", "estop", "reset"):
            assert block[row, col["phase"]] == int(TrialPhase.from_label(d["phase"])), d
    assert np.all(np.asarray(markers.arrived) - marker_stamps < 0.5)
