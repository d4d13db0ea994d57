"""A session run from the operator console (Debian's Chromium through Playwright) against
`phrilab serve --robot franka://... --sensors netft://...`: the franka-sim test robot through
libfranka, two emulated ATI Net F/T boxes, and a scripted participant in a process of its own
(beside the boxes, as a person and two sensor boxes are beside the station's computer) who
pushes the drill through free space into a workpiece (a spring 80 mm out), holds on, and pulls
back when the prompt says RETRACT. The console arms the trial with the rules source; the
participant's prompt page goes START -> progress -> RETRACT and the session completes.

Screenshots land in artifacts/screenshots/ (franka-*.png)."""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from benchmarks.franka_sim import FrankaSim
from controller.drivers.netft_emulator import NetFTEmulator
from controller.stream import StreamError, StreamReader, stream_name
from controller.wire import PHASE

pytestmark = [pytest.mark.browser, pytest.mark.franka, pytest.mark.slow]

SHOTS = Path(__file__).resolve().parent.parent / "artifacts" / "screenshots"
VIEWPORT = {"width": 1366, "height": 768}
# The workpiece's surface along the drilling axis, from home. The approach must outlast the
# subtask processor's 1 s hold (controller.processor.HOLD_S): a processed label changes at
# most once a second, so with the surface 30 mm out (0.8 s at C1's 37.5 mm/s under the push)
# Driving was still held when the bit reached the depth limit, the label never became Contact
# and the prompt went START -> RETRACT with no progress screen. 80 mm is about 2 s.
SURFACE_M = 0.08
STIFFNESS_NPM = 500.0  # the workpiece pushing back: 30 mm deep at rest under the push
PUSH_N = 15.0
PULL_N = -10.0


class Participant:
    """Forces on the two sensors from the trial phase and the drill's position (the stream):
    F_h the human's push, F_int = F_h minus the workpiece's reaction."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.phase = PHASE.NONE
        self.x_m = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self.boxes = (
            NetFTEmulator(lambda: (0.0, 0.0, self.forces()[0], 0.0, 0.0, 0.0), name="int"),
            NetFTEmulator(lambda: (0.0, 0.0, self.forces()[1], 0.0, 0.0, 0.0), name="human"),
        )

    def forces(self) -> tuple[float, float]:
        ph = self.phase
        f_h = (
            PUSH_N if PHASE.ARMED <= ph <= PHASE.CONTACT else PULL_N if ph == PHASE.TARGET else 0.0
        )
        reaction = STIFFNESS_NPM * max(0.0, self.x_m - SURFACE_M)
        return f_h - reaction, f_h

    @property
    def sensors(self) -> str:
        a, b = (f"netft://127.0.0.1:{box.port}" for box in self.boxes)
        return f"{a},{b}"

    def start(self) -> None:
        for box in self.boxes:
            box.start()

    def watch(self) -> None:
        self._thread.start()

    def _watch(self) -> None:
        reader: StreamReader | None = None
        while not self._stop.wait(0.002):
            if reader is None:
                try:  # the station may not have started its controller yet
                    reader = StreamReader(stream_name(self.data_dir), start="newest")
                except (OSError, ValueError, StreamError):
                    continue
            recs = reader.read().records
            if recs.size:
                self.phase = int(recs["phase"][-1])
                self.x_m = float(recs["x_m"][-1])

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        for box in self.boxes:
            box.stop()


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[FrankaSim]:
    with FrankaSim.start(log_dir=tmp_path, comm_constraints=False) as s:
        yield s


def _participant_process(data_dir: str, sensors: Any, stop: Any) -> None:
    """The participant and its two boxes, until `stop` is set: in their own process, so the
    boxes' 1 kHz streams never wait for this test's browser driver (one GIL, and on a 2-core
    machine a box that misses 0.45 s faults the trial: the sensors' staleness limit)."""
    p = Participant(Path(data_dir))
    p.start()
    try:
        sensors.put(p.sensors)
        p.watch()
        stop.wait()
    finally:
        p.stop()


@pytest.fixture
def participant(tmp_path: Path) -> Iterator[str]:
    """The participant's process; yields the --sensors URL of its boxes. It watches the
    stream of the station's data directory (tmp_path / "data") from the start."""
    ctx = multiprocessing.get_context("spawn")
    sensors, stop = ctx.Queue(), ctx.Event()
    proc = ctx.Process(
        target=_participant_process, args=(str(tmp_path / "data"), sensors, stop), daemon=True
    )
    proc.start()
    try:
        yield sensors.get(timeout=60)
    finally:
        stop.set()
        proc.join(10)
        if proc.is_alive():
            proc.kill()
            proc.join(5)


def test_a_franka_session_from_the_console(
    browser: Any, sim: FrankaSim, participant: str, serve_process: Any
) -> None:
    from playwright.sync_api import expect

    station = serve_process(
        extra=[
            "--robot",
            # The test robot shares a loaded 2-core machine with its own physics, two
            # browsers and the sensor boxes: 600 ms (the real robot's is 20 ms), which also
            # sets the sensors' staleness limit to 0.9 s (1.5x; controller.process).
            f"{sim.url}?timeout_ms=600",
            "--sensors",
            participant,
            "--rate",
            "1000",  # real-time scheduling on (the default): libfranka's 1 kHz needs it
        ]
    )
    api = station.client()
    assert api.get("/api/controller").json()["status"]["robot"]["driver"].startswith("franka://")
    made = api.post(
        "/api/participants", json={"code": "F01", "consented_at": "2026-12-17T09:00:00Z"}
    )
    assert made.status_code == 201, made.text
    protocol = api.post(
        "/api/protocols", json={"name": "franka", "conditions": ["C1"], "repetitions": 1, "seed": 3}
    )
    assert protocol.status_code == 201, protocol.text
    session = api.post(
        "/api/sessions", json={"participant_code": "F01", "protocol_id": protocol.json()["id"]}
    )
    assert session.status_code == 201, session.text
    sid = session.json()["id"]
    assert api.post(f"/api/sessions/{sid}/start").status_code == 200
    (trial,) = api.get(f"/api/sessions/{sid}").json()["trials"]

    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    page.set_default_timeout(20_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{station.base_url}/?token={station.token}#/station")
    expect(page.locator("#controller-text")).to_contain_text("Running")
    expect(page.locator("body")).to_contain_text("franka://")
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "franka-01-station.png"), full_page=True)

    prompt = browser.new_context(viewport=VIEWPORT).new_page()
    prompt.goto(station.base_url + "/prompt")
    prompt.wait_for_function("() => window.phrilabPrompt && window.phrilabPrompt.connected")

    page.keyboard.press("4")
    expect(page.locator("#arm")).to_be_enabled()
    page.select_option("#arm-source", "rules")  # no ground truth from a real robot
    page.click("#arm")
    deadline = time.monotonic() + 15
    while api.get(f"/api/trials/{trial['id']}").json()["status"] == "pending":
        if time.monotonic() > deadline:
            page.screenshot(path=str(SHOTS / "franka-failed-arm.png"), full_page=True)
            raise AssertionError("the console did not arm the trial")
        time.sleep(0.1)
    prompt.wait_for_function(
        "() => window.phrilabPrompt.applied.some(e => e.screen === 'progress')", timeout=60_000
    )
    page.screenshot(path=str(SHOTS / "franka-02-trial-running.png"), full_page=True)
    prompt.screenshot(path=str(SHOTS / "franka-03-prompt-progress.png"), full_page=True)
    prompt.wait_for_function(
        "() => window.phrilabPrompt.applied.some(e => e.screen === 'retract')", timeout=60_000
    )
    deadline = time.monotonic() + 60
    while (status := api.get(f"/api/trials/{trial['id']}").json()["status"]) != "completed":
        assert status in ("armed", "running"), status
        assert time.monotonic() < deadline, status
        time.sleep(0.1)
    screens = prompt.evaluate("window.phrilabPrompt.applied.map(e => e.screen)")
    assert screens.index("start") < screens.index("progress") < screens.index("retract"), screens
    expect(page.locator("#s-summary")).to_contain_text("completed")
    page.screenshot(path=str(SHOTS / "franka-04-session-completed.png"), full_page=True)
    controller = api.get("/api/controller").json()["status"]
    assert controller["robot"]["fault"] == "" and controller["robot"]["link"]["faults"] == 0
    assert not errors, errors
