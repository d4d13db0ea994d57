"""server/messages.py: every WebSocket message round-trips through its JSON, the browser's
messages are parsed or ignored (never an error), and what the hubs send is that JSON."""

from __future__ import annotations

import asyncio
import json
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest

from server.messages import (
    CLIENT_MESSAGES,
    SERVER_MESSAGES,
    Ack,
    Auth,
    ControllerEvent,
    ControllerEventMessage,
    ControllerExited,
    ControllerStarted,
    ControllerView,
    ErrorMessage,
    Hello,
    PhaseMessage,
    Ping,
    PingRequest,
    Pong,
    Prompt,
    PromptMirror,
    ServerMessage,
    SessionMessage,
    State,
    TrialMessage,
    from_console,
    from_prompt_page,
    message_type,
    to_json,
)
from server.prompts import BroadcastHub, PromptHub, PromptInputs, prompt_for
from server.schemas import SessionPublic, TrialPublic

NOW = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
PROMPT = Prompt(id=3, **prompt_for(PromptInputs(phase=2)), cause="phase", event_mono_ns=1)
TRIAL = TrialPublic(
    id=1,
    session_id=2,
    slot=0,
    attempt=1,
    latest=True,
    condition_name="C1",
    condition={"name": "C1"},
    status="running",
    started_at=NOW,
    ended_at=None,
    surface_x_m=None,
    target_depth_m=0.005,
    notes=None,
    invalid=False,
    invalid_reason=None,
    n_samples=0,
    n_gaps=0,
    simulated=True,
    controller_trial_id=1,
    model_id=None,
    model_sha256=None,
    created_at=NOW,
)
SESSION = SessionPublic(
    id=2,
    participant_id=1,
    participant_code="P01",
    protocol_id=1,
    protocol_name="p",
    condition_order=["C1"],
    order_seed=1,
    order_inputs={},
    status="running",
    simulated=True,
    current_slot=0,
    n_slots=1,
    n_completed=0,
    next_trial_id=None,
    active_trial_id=1,
    station="unit",
    notes=None,
    created_at=NOW,
    started_at=NOW,
    ended_at=None,
)
STATE = State(
    wall_time=NOW.isoformat(),
    mono_ns=5,
    controller=ControllerView(supervisor={"state": "disabled"}, reachable=False, status=None),
    live={"attached": False, "phase": "none"},
    session=None,
    trial=None,
    prompt=PROMPT,
    recorder={"queued": 0},
    liveview=None,
)
EVENT = ControllerEvent(
    trial_id=None,
    session_id=None,
    seq=1,
    t_s=0.5,
    code=4,
    value=0.001,
    text="contact",
    kind="phase",
    wire_kind="phase",
    controller_trial_id=0,
    wall_time=NOW.isoformat(),
    event_mono_ns=None,
    detected_mono_ns=9,
)
EXAMPLES: list[ServerMessage] = [
    Ping(mono_ns=1),
    Pong(mono_ns=2),
    PROMPT,
    ErrorMessage(detail="invalid operator token"),
    STATE,
    Hello(version="1.0", state=STATE),
    ControllerEventMessage(event=EVENT),
    PhaseMessage(trial_id=1, phase="contact", previous=3, seq=9, t_s=1.5, text=""),
    PromptMirror(prompt=PROMPT),
    TrialMessage(trial=TRIAL),
    SessionMessage(session=SESSION),
    ControllerStarted(pid=42),
    ControllerExited(reason="killed by SIGKILL"),
]


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in EXAMPLES} == set(SERVER_MESSAGES)


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_server_message_round_trips(message: ServerMessage) -> None:
    text = to_json(message)
    data = json.loads(text)
    assert data["type"] == message_type(type(message))
    assert type(message).model_validate_json(text) == message


def test_times_keep_their_spelling() -> None:
    trial = json.loads(to_json(TrialMessage(trial=TRIAL)))["trial"]
    assert trial["started_at"] == "2026-01-02T03:04:05Z"  # pydantic's, as the API's
    assert json.loads(to_json(STATE))["wall_time"] == "2026-01-02T03:04:05+00:00"


def test_numpy_numbers_are_plain_and_nan_is_refused() -> None:
    state = STATE.model_copy(update={"live": {"seq": np.int64(7), "x_m": np.float32(0.5)}})
    assert json.loads(to_json(state))["live"] == {"seq": 7, "x_m": 0.5}
    with pytest.raises(ValueError):
        to_json(PhaseMessage(trial_id=1, phase="x", previous=0, seq=0, t_s=float("nan"), text=""))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"type": "ack", "id": 4}', Ack(type="ack", id=4)),
        ('{"type": "ping"}', PingRequest(type="ping")),
        ('{"type": "ack"}', None),
        ('{"type": "auth", "token": "t"}', None),  # not the prompt page's
        ('{"type": "wave"}', None),
        ("[1, 2]", None),
        ("not json", None),
    ],
)
def test_prompt_page_messages(text: str, expected: Any) -> None:
    assert from_prompt_page(text) == expected


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"type": "auth", "token": "t"}', Auth(type="auth", token="t")),
        ('{"type": "auth", "token": 5}', None),
        ('{"type": "ping", "extra": 1}', PingRequest(type="ping")),
        ('{"type": "ack", "id": 1}', None),
    ],
)
def test_console_messages(text: str, expected: Any) -> None:
    assert from_console(text) == expected


def test_client_message_types_are_listed() -> None:
    assert {message_type(m) for m in CLIENT_MESSAGES} == {"ping", "ack", "auth"}


def test_the_prompt_hub_sends_the_models_json_stamped_on_delivery() -> None:
    async def run() -> list[dict[str, Any]]:
        hub = BroadcastHub(latest_only=True)
        hub.bind(asyncio.get_running_loop())
        prompts = PromptHub(hub)
        sub = hub.subscribe(first=prompts.current)
        sent = prompts.update(cause="session", session_status="paused")
        assert sent is not None and sent.screen == "paused"
        got = []
        while (text := await sub.get(timeout_s=0.05)) is not None:
            got.append(json.loads(text))
        assert Prompt.model_validate(got[-1]).id == sent.id
        assert got[-1]["published_mono_ns"] >= sent.published_mono_ns  # when the loop sent it
        return got

    got = asyncio.run(run())
    assert [m["screen"] for m in got] == ["paused"]  # latest only: the first was replaced
