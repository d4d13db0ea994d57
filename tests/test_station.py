"""The station's wiring (server/station.py, server/listener.py) in a real app without a
controller process: the recorder's listener is its own object, and what it hears reaches
the prompt page, the operator console and the trial service; a unit table of the listener
against real hubs on an event loop."""

from __future__ import annotations

import asyncio
import json
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.orm import Session

from controller.wire import SafetyFlag, TrialPhase
from server.listener import StationListener
from server.models import Trial, TrialStatus
from server.prompts import BroadcastHub, ControllerState, PromptHub
from server.recorder import PhaseChange, RecorderListener
from server.station import Station

TOKEN = "station-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client(engine: Any, db_url: str, tmp_path: Path) -> Iterator[Any]:
    with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    settings = get_settings(
        data_dir=tmp_path / "data", database_url=db_url, operator_token=TOKEN, station="unit"
    )
    app = create_app(settings, ServerOptions(controller=False, flush_s=0.05))
    with TestClient(app, raise_server_exceptions=False) as c:
        c.headers.update(AUTH)
        yield c


def change(phase: TrialPhase, trial_id: int = 7, previous: int = 0) -> PhaseChange:
    return PhaseChange(
        trial_id=trial_id,
        phase=int(phase),
        previous=previous,
        seq=1234,
        t_s=2.468,
        event_mono_ns=time.monotonic_ns(),
        detected_mono_ns=time.monotonic_ns(),
        label=0,
        depth_m=0.0,
        text=phase.name.lower(),
    )


def next_of(ws: Any, kind: str, limit: int = 200) -> dict[str, Any]:
    for _ in range(limit):
        message = ws.receive_json()
        if message.get("type") == kind:
            return message
    raise AssertionError(f"no {kind} message")


def test_the_station_is_not_the_recorders_listener(client: Any) -> None:
    station: Station = client.app.state.station
    assert not isinstance(station, RecorderListener)
    assert isinstance(station.listener, StationListener)
    assert station.recorder.listener is station.listener
    assert station.listener.supervised is False  # --no-controller: the stream says up or down


def test_a_phase_change_reaches_the_prompt_page_and_the_console(client: Any) -> None:
    station: Station = client.app.state.station
    with (
        client.websocket_connect(f"/ws/operator?token={TOKEN}") as operator,
        client.websocket_connect("/ws/prompt") as prompt,
    ):
        assert operator.receive_json()["type"] == "hello"
        assert prompt.receive_json()["screen"] == "waiting"
        station.listener.on_phase(change(TrialPhase.ARMED))  # a thread other than the loop's
        shown = next_of(prompt, "prompt")
        assert (shown["screen"], shown["title"], shown["phase"]) == ("start", "START", "armed")
        assert shown["cause"] == "phase" and shown["event_mono_ns"] <= shown["published_mono_ns"]
        mirrored = next_of(operator, "prompt")  # the mirror is sent first, then the phase
        assert mirrored["prompt"]["id"] == shown["id"]
        phase = next_of(operator, "phase")
        assert phase == {
            "type": "phase",
            "trial_id": 7,
            "phase": "armed",
            "previous": 0,
            "seq": 1234,
            "t_s": 2.468,
            "text": "armed",
        }


def test_a_finished_trial_reaches_the_trial_service_and_the_console(
    client: Any, engine: Any
) -> None:
    participant = client.post(
        "/api/participants", json={"code": "P1", "consented_at": "2025-03-01T09:00:00Z"}
    )
    protocol = client.post(
        "/api/protocols", json={"name": "p", "conditions": ["C1"], "repetitions": 1}
    )
    session = client.post(
        "/api/sessions",
        json={"participant_id": participant.json()["id"], "protocol_id": protocol.json()["id"]},
    ).json()
    client.post(f"/api/sessions/{session['id']}/start")
    trial_id = session["trials"][0]["id"]
    with Session(engine) as s, s.begin():  # what the recorder commits before it tells
        trial = s.get(Trial, trial_id)
        assert trial is not None
        trial.status = TrialStatus.COMPLETED
    station: Station = client.app.state.station
    with client.websocket_connect(f"/ws/operator?token={TOKEN}") as operator:
        assert operator.receive_json()["type"] == "hello"
        station.listener.on_trial_update(trial_id, TrialStatus.COMPLETED, "done")
        assert next_of(operator, "session")["session"]["status"] == "completed"  # the last slot
        assert next_of(operator, "trial")["trial"]["status"] == "completed"
    assert client.get("/api/sessions/active").status_code == 404


# ---------------------------------------------------------------------------- the listener


class Console:
    """An operator hub on a running event loop, and what it delivered."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.hub = BroadcastHub()
        self.hub.bind(loop)
        self.sub = self.hub.subscribe()

    async def messages(self) -> list[dict[str, Any]]:
        out = []
        while (text := await self.sub.get(timeout_s=0.05)) is not None:
            out.append(json.loads(text))
        return out


def listener_for(
    loop: asyncio.AbstractEventLoop, **kwargs: Any
) -> tuple[StationListener, Console, PromptHub]:
    console = Console(loop)
    prompts = PromptHub()
    prompts.hub.bind(loop)
    defaults: dict[str, Any] = {
        "on_trial_update": lambda *update: None,
        "mono_ns": lambda t_s: 1000 + int(t_s * 1e9),
        "supervised": True,
    }
    return StationListener(prompts, console.hub, **{**defaults, **kwargs}), console, prompts


def test_progress_drives_the_bar_and_a_latched_stop() -> None:
    async def run() -> None:
        listener, _, prompts = listener_for(asyncio.get_running_loop())
        listener.on_phase(change(TrialPhase.CONTACT))
        time.sleep(0.05)  # the bar moves at most every PROGRESS_PERIOD_S
        live = {"phase_code": int(TrialPhase.CONTACT), "label": 2, "t_s": 3.0, "depth_m": 0.002}
        listener.on_progress(live)
        assert prompts.current.screen == "progress" and prompts.current.progress == 0.4
        assert prompts.current.event_mono_ns == 1000 + 3_000_000_000  # the clock map's time
        stop = int(SafetyFlag.ESTOP)
        listener.on_progress({**live, "phase_code": int(TrialPhase.DRIVING), "safety_flags": stop})
        assert prompts.current.screen == "fault" and prompts.inputs.latched == stop

    asyncio.run(run())


def test_controller_events_reach_the_console_and_a_bad_one_is_dropped() -> None:
    async def run() -> None:
        listener, console, _ = listener_for(asyncio.get_running_loop())
        event = {
            "trial_id": 7,
            "session_id": 3,
            "seq": 10,
            "t_s": 0.02,
            "code": 16,
            "value": None,
            "text": "e-stop: operator",
            "details": None,
            "kind": "safety",
            "wire_kind": "safety",
            "controller_trial_id": 7,
            "wall_time": "2026-01-01T00:00:00+00:00",
            "event_mono_ns": 5,
            "detected_mono_ns": 6,
        }
        listener.on_controller_event(event)
        listener.on_controller_event({**event, "seq": "not a number"})
        got = await console.messages()
        assert got == [{"type": "event", "event": event}]

    asyncio.run(run())


def test_the_stream_sets_the_controller_state_only_without_a_supervisor() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        supervised, _, prompts = listener_for(loop, supervised=True)
        supervised.on_stream(False)
        assert prompts.inputs.controller is ControllerState.STARTING  # the supervisor decides
        alone, _, prompts = listener_for(loop, supervised=False)
        alone.on_stream(True)
        assert prompts.inputs.controller is ControllerState.UP
        alone.on_stream(False)
        assert prompts.inputs.controller is ControllerState.DOWN

    asyncio.run(run())


def test_a_failing_trial_update_does_not_stop_the_writer(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[tuple[int, TrialStatus, str]] = []

    def fails(trial_id: int, status: TrialStatus, reason: str) -> None:
        seen.append((trial_id, status, reason))
        raise RuntimeError("database gone")

    async def run() -> None:
        listener, _, _ = listener_for(asyncio.get_running_loop(), on_trial_update=fails)
        listener.on_trial_update(4, TrialStatus.FAULTED, "why")

    asyncio.run(run())
    assert seen == [(4, TrialStatus.FAULTED, "why")]
    assert "trial 4 update" in caplog.text
