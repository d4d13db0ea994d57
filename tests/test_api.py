"""The HTTP API and WebSockets against the app (TestClient), on SQLite and PostgreSQL, without
a controller process (tests/test_api_e2e.py runs the real one): resources, the session and
trial state machines, the operator token, and every kind of bad input -> a 4xx that says what
is wrong, with nothing half-written."""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.models import Event, Participant, Protocol, StudySession, Trial, TrialStatus
from server.orders import make_order

TOKEN = "unit-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BODY_LIMIT = 64 * 1024


@pytest.fixture
def app_client(engine: Any, db_url: str, tmp_path: Path) -> Iterator[Any]:
    with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    settings = get_settings(
        data_dir=tmp_path / "data",
        database_url=db_url,
        operator_token=TOKEN,
        max_body_bytes=BODY_LIMIT,
        station="unit",
    )
    options = ServerOptions(controller=False, flush_s=0.05, poll_s=0.005)
    app = create_app(settings, options)
    with TestClient(app, raise_server_exceptions=False) as client:
        client.headers.update(AUTH)
        yield client


def count(engine: Any, model: Any) -> int:
    with Session(engine) as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def participant(client: Any, code: str = "P01", consented: bool = True) -> dict[str, Any]:
    body: dict[str, Any] = {"code": code}
    if consented:
        body["consented_at"] = "2025-03-01T09:00:00Z"
    response = client.post("/api/participants", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def protocol(client: Any, **overrides: Any) -> dict[str, Any]:
    body = {"name": "study", "conditions": ["C1", "C2", "C3"], "repetitions": 2, "seed": 7}
    response = client.post("/api/protocols", json={**body, **overrides})
    assert response.status_code == 201, response.text
    return response.json()


def running_session(client: Any, code: str = "P01") -> dict[str, Any]:
    pid = participant(client, code)["id"]
    prot = protocol(client, name=f"study-{code}")
    session = client.post("/api/sessions", json={"participant_id": pid, "protocol_id": prot["id"]})
    assert session.status_code == 201, session.text
    started = client.post(f"/api/sessions/{session.json()['id']}/start")
    assert started.status_code == 200, started.text
    return started.json()


def set_trial_status(engine: Any, trial_id: int, status: TrialStatus) -> None:
    with Session(engine) as s, s.begin():
        trial = s.get(Trial, trial_id)
        assert trial is not None
        trial.status = status
        trial.started_at = datetime.now(UTC)


# ---------------------------------------------------------------------------- the token


def test_every_write_and_participant_read_needs_the_token(app_client: Any) -> None:
    anonymous = {"Authorization": ""}
    for method, path in [
        ("get", "/api/participants"),
        ("post", "/api/participants"),
        ("get", "/api/participants/1"),
        ("get", "/api/sessions"),
        ("post", "/api/sessions"),
        ("get", "/api/trials/1"),
        ("post", "/api/trials/1/arm"),
        ("post", "/api/controller/estop"),
        ("get", "/api/controller"),
        ("post", "/api/protocols"),
    ]:
        response = app_client.request(method, path, headers=anonymous, json={})
        assert response.status_code == 401, (method, path, response.text)
        assert "operator token required" in response.json()["detail"]
        assert response.headers["www-authenticate"].startswith("Bearer")
    wrong = app_client.get("/api/participants", headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401 and wrong.json()["detail"] == "invalid operator token"
    basic = app_client.get("/api/participants", headers={"Authorization": "Basic dXNlcg=="})
    assert basic.status_code == 401 and "Bearer TOKEN" in basic.json()["detail"]


def test_public_pages_need_no_token_and_show_nothing_personal(app_client: Any) -> None:
    participant(app_client, "SECRET-CODE-42")
    anonymous = {"Authorization": ""}
    assert app_client.get("/api/health", headers=anonymous).json()["status"] == "ok"
    page = app_client.get("/prompt", headers=anonymous)
    assert page.status_code == 200 and "prompt.js" in page.text
    assert app_client.get("/ui/prompt.js", headers=anonymous).status_code == 200
    paths = app_client.get("/openapi.json", headers=anonymous).json()["paths"]
    assert {
        "/api/participants",
        "/api/trials/{trial_id}/arm",
        "/api/protocols/{protocol_id}/preview",
    } <= set(paths)
    with app_client.websocket_connect("/ws/prompt", headers=anonymous) as ws:
        first = ws.receive_json()
    assert first["type"] == "prompt" and first["screen"] == "waiting"
    assert "SECRET-CODE-42" not in str(first)


def test_the_console_loads_its_plot_library_from_the_station(app_client: Any) -> None:
    index = app_client.get("/").text
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", index)  # nothing from outside
    assert '<script src="/ui/vendor/uplot/uPlot.iife.min.js">' in index
    vendor = Path(__file__).resolve().parent.parent / "ui" / "vendor" / "uplot"
    version = (vendor / "VERSION").read_text().strip()
    served = app_client.get("/ui/vendor/uplot/uPlot.iife.min.js")
    assert served.status_code == 200 and "javascript" in served.headers["content-type"]
    assert served.text.startswith(f"/*! https://github.com/leeoniya/uPlot (v{version}) */")
    assert app_client.get("/ui/vendor/uplot/uPlot.min.css").status_code == 200
    assert f"**{version}**" in (vendor / "README.md").read_text()


# ---------------------------------------------------------------------------- participants


def test_participant_crud(app_client: Any) -> None:
    created = participant(app_client, "P07")
    assert created["code"] == "P07" and created["consented_at"].startswith("2025-03-01T09:00")
    pid = created["id"]
    changed = app_client.patch(f"/api/participants/{pid}", json={"age": 31, "handedness": "left"})
    assert changed.status_code == 200 and changed.json()["age"] == 31
    listed = app_client.get("/api/participants", params={"code": "P0"}).json()
    assert listed["count"] == 1 and listed["data"][0]["handedness"] == "left"
    assert app_client.get(f"/api/participants/{pid}").json()["age"] == 31
    assert app_client.delete(f"/api/participants/{pid}").status_code == 204
    missing = app_client.get(f"/api/participants/{pid}")
    assert missing.status_code == 404
    assert missing.json()["detail"] == f"no participant with id {pid}"


def test_duplicate_code_is_409_and_writes_nothing(app_client: Any, engine: Any) -> None:
    participant(app_client, "P01")
    again = app_client.post("/api/participants", json={"code": "P01", "age": 40})
    assert again.status_code == 409
    assert again.json()["detail"] == "participant code 'P01' is already taken"
    other = participant(app_client, "P02")
    clash = app_client.patch(f"/api/participants/{other['id']}", json={"code": "P01"})
    assert clash.status_code == 409
    assert count(engine, Participant) == 2


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"code": ""}, "code"),
        ({"code": "Jane Doe"}, "code"),  # a space: not a code (names are never stored)
        ({"code": "P1", "age": 0}, "age"),
        ({"code": "P1", "sex": "robot"}, "sex"),
        ({"code": "P1", "consented_at": "2025-01-01T10:00:00"}, "consented_at"),  # naive time
        ({"code": "P1", "shoe_size": 44}, "shoe_size"),
        ({"age": 30}, "code"),
    ],
)
def test_invalid_participant_is_422_naming_the_field(
    app_client: Any, engine: Any, body: dict[str, Any], field: str
) -> None:
    response = app_client.post("/api/participants", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(field + ":")
    assert count(engine, Participant) == 0


def test_malformed_json_oversized_body_and_unknown_route(app_client: Any, engine: Any) -> None:
    bad = app_client.post(
        "/api/participants", content=b'{"code": "P1",', headers={"content-type": "application/json"}
    )
    assert bad.status_code == 422 and bad.json()["detail"].startswith("malformed JSON")
    huge = app_client.post(
        "/api/participants",
        content=b'{"code": "P1", "notes": "' + b"x" * BODY_LIMIT + b'"}',
        headers={"content-type": "application/json"},
    )
    assert huge.status_code == 413
    assert huge.json()["detail"] == f"request body too large: the limit is {BODY_LIMIT} bytes"

    def chunks() -> Iterator[bytes]:  # no Content-Length: the limit counts what arrives
        yield b'{"code": "P1", "notes": "'
        for _ in range(BODY_LIMIT // 1024 + 1):
            yield b"y" * 1024
        yield b'"}'

    streamed = app_client.post(
        "/api/participants", content=chunks(), headers={"content-type": "application/json"}
    )
    assert streamed.status_code == 413
    assert count(engine, Participant) == 0
    assert app_client.get("/api/nothing-here").status_code == 404


def test_unexpected_errors_are_json_500(app_client: Any) -> None:
    def boom() -> None:
        raise RuntimeError("kaboom")

    app_client.app.add_api_route("/api/boom", boom)
    response = app_client.get("/api/boom")
    assert response.status_code == 500
    assert response.json() == {"detail": "internal error (RuntimeError): see the server log"}


# ---------------------------------------------------------------------------- protocols


def test_protocol_stores_full_snapshots_of_library_and_inline_conditions(app_client: Any) -> None:
    from controller.conditions import library

    inline = {
        "name": "soft",
        "controller": "ioac",
        "m": 40,
        "b": {"idle": 300, "driving": 150, "contact": 500},
        "schedule": "subtask",
    }
    made = protocol(app_client, conditions=["C3", inline], repetitions=3, order_policy="blocked")
    assert made["conditions"][0] == library()["C3"].to_dict()
    assert made["conditions"][1]["b"] == {"idle": 300.0, "driving": 150.0, "contact": 500.0}
    assert made["conditions"][1]["alpha"] == {"idle": 1.0, "driving": 1.0, "contact": 1.0}
    assert made["n_slots"] == 6 and made["locked"] is False and made["target_depth_m"] == 0.005
    random_seed = protocol(app_client, name="seeded by the server", seed=None)
    assert isinstance(random_seed["seed"], int) and random_seed["seed"] >= 0


@pytest.mark.parametrize(
    ("conditions", "message"),
    [
        (["C9"], "conditions[0]: unknown condition 'C9'"),
        (["C1", {"name": "bad", "controller": "ioac", "m": 50, "b": -3}], "conditions[1]: "),
        (
            [
                {
                    "name": "x",
                    "controller": "ioac",
                    "schedule": "subtask",
                    "m": 50,
                    "b": {"idle": 1, "driving": "fast", "contact": 3},
                }
            ],
            "b.driving",
        ),
        ([{"name": "f", "controller": "ioac", "m": 50, "b": 400, "alpha": 0.9}], "alpha"),
        (["C1", "C1"], "duplicate condition name(s) C1"),
        ([], "conditions:"),
    ],
)
def test_invalid_conditions_are_422_naming_the_field(
    app_client: Any, engine: Any, conditions: list[Any], message: str
) -> None:
    response = app_client.post(
        "/api/protocols", json={"name": "bad", "conditions": conditions, "repetitions": 1}
    )
    assert response.status_code == 422, response.text
    assert message in response.json()["detail"]
    assert count(engine, Protocol) == 0


def test_protocol_preview_matches_the_order_a_session_gets_and_then_locks(
    app_client: Any, engine: Any
) -> None:
    made = protocol(app_client, order_policy="per-participant")
    need_code = app_client.get(f"/api/protocols/{made['id']}/preview")
    assert need_code.status_code == 422 and "participant_code" in need_code.json()["detail"]
    preview = app_client.get(
        f"/api/protocols/{made['id']}/preview", params={"participant_code": "P05"}
    ).json()
    expected = make_order(
        ["C1", "C2", "C3"],
        2,
        "per-participant",
        7,
        participant_code="P05",
        completed_participants=0,
    )
    assert preview["conditions_by_slot"] == list(expected.conditions_by_slot)
    pid = participant(app_client, "P05")["id"]
    session = app_client.post(
        "/api/sessions", json={"participant_id": pid, "protocol_id": made["id"]}
    ).json()
    assert session["condition_order"] == preview["conditions_by_slot"]
    assert session["order_inputs"] == expected.provenance()
    locked = app_client.get(f"/api/protocols/{made['id']}").json()
    assert locked["locked"] is True
    refused = app_client.patch(f"/api/protocols/{made['id']}", json={"repetitions": 5})
    assert refused.status_code == 409 and "locked" in refused.json()["detail"]
    renamed = app_client.patch(f"/api/protocols/{made['id']}", json={"description": "pilot"})
    assert renamed.status_code == 200 and renamed.json()["description"] == "pilot"
    assert app_client.delete(f"/api/protocols/{made['id']}").status_code == 409
    same_name = app_client.post("/api/protocols", json={"name": "study", "conditions": ["C1"]})
    assert same_name.status_code == 409


def test_conditions_library_and_validation(app_client: Any) -> None:
    listed = app_client.get("/api/conditions").json()
    names = [c["name"] for c in listed["data"]]
    assert names == ["C1", "C2", "C3", "F200", "FO200", "T1", "T2", "T3"]
    assert app_client.get("/api/conditions/C2").json()["b"]["driving"] == 200.0
    assert app_client.get("/api/conditions/Z").status_code == 404
    ok = app_client.post(
        "/api/conditions/validate",
        json={"name": "n", "controller": "foac", "m": 50, "b": 300, "alpha": 0.9},
    )
    assert ok.status_code == 200 and ok.json()["alpha"] == 0.9
    bad = app_client.post("/api/conditions/validate", json={"name": "n", "controller": "pid"})
    assert bad.status_code == 422 and "controller" in bad.json()["detail"]


def test_condition_responses_are_the_stored_snapshots_exactly(app_client: Any) -> None:
    from controller.conditions import library

    listed = app_client.get("/api/conditions").json()
    assert listed["data"] == [c.to_dict() for c in library().values()]  # no added null keys
    assert app_client.get("/api/conditions/T2").json() == library()["T2"].to_dict()
    schemas = app_client.get("/openapi.json").json()["components"]["schemas"]
    assert {"ConditionSnapshot", "ConditionSpec", "ModelPublic", "ModelsPublic"} <= set(schemas)
    spec = schemas["ConditionSpec"]["properties"]
    assert spec["controller"]["enum"] == ["ioac", "foac"]
    unknown = app_client.post(
        "/api/conditions/validate",
        json={"name": "n", "controller": "foac", "m": 50, "b": 300, "stiffness": 3},
    )
    assert unknown.status_code == 422 and "stiffness" in unknown.json()["detail"]


def test_metrics_live_with_the_trials_and_keep_their_path(app_client: Any) -> None:
    paths = app_client.get("/openapi.json").json()["paths"]
    assert paths["/api/trials/{trial_id}/metrics"]["get"]["tags"] == ["trials"]
    missing = app_client.get("/api/trials/999/metrics")
    assert missing.status_code == 404 and missing.json()["detail"] == "no trial with id 999"
    assert app_client.post("/api/trials/999/metrics").status_code == 405
    assert (
        app_client.get("/api/trials/999/metrics", headers={"Authorization": ""}).status_code == 401
    )


# ---------------------------------------------------------------------------- sessions


def test_session_creates_pending_trials_and_runs_its_state_machine(
    app_client: Any, engine: Any
) -> None:
    pid = participant(app_client, "P01", consented=False)["id"]
    prot = protocol(app_client)
    made = app_client.post(
        "/api/sessions", json={"participant_code": "P01", "protocol_id": prot["id"]}
    )
    assert made.status_code == 201
    session = made.json()
    assert session["status"] == "planned" and session["n_slots"] == 6
    assert [(t["slot"], t["attempt"], t["status"]) for t in session["trials"]] == [
        (slot, 1, "pending") for slot in range(6)
    ]
    assert [t["condition_name"] for t in session["trials"]] == session["condition_order"]
    assert session["next_trial_id"] == session["trials"][0]["id"]
    assert session["simulated"] is True  # the station's robot is the simulation
    sid = session["id"]
    no_consent = app_client.post(f"/api/sessions/{sid}/start")
    assert no_consent.status_code == 409 and "consent" in no_consent.json()["detail"]
    app_client.patch(f"/api/participants/{pid}", json={"consented_at": "2025-03-01T09:00:00Z"})
    assert app_client.post(f"/api/sessions/{sid}/resume").status_code == 409
    assert app_client.post(f"/api/sessions/{sid}/start").json()["status"] == "running"
    assert app_client.get("/api/sessions/active").json()["id"] == sid
    second = running_session_attempt(app_client, prot["id"])
    assert second.status_code == 409 and f"session {sid} is running" in second.json()["detail"]
    assert app_client.post(f"/api/sessions/{sid}/pause").json()["status"] == "paused"
    assert app_client.post(f"/api/sessions/{sid}/pause").status_code == 409
    assert app_client.post(f"/api/sessions/{sid}/resume").json()["status"] == "running"
    done = app_client.post(f"/api/sessions/{sid}/complete").json()
    assert done["status"] == "completed" and done["ended_at"] is not None
    assert app_client.get("/api/sessions/active").status_code == 404
    assert app_client.post(f"/api/sessions/{sid}/abort").status_code == 409
    events = app_client.get(f"/api/sessions/{sid}/events").json()["data"]
    texts = [e["text"] for e in events if e["kind"] == "operator"]
    assert texts[:1] == ["create session"] and "complete session" in texts


def running_session_attempt(client: Any, protocol_id: int) -> Any:
    participant(client, "P02")
    other = client.post(
        "/api/sessions", json={"participant_code": "P02", "protocol_id": protocol_id}
    )
    return client.post(f"/api/sessions/{other.json()['id']}/start")


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ({"participant_id": 99, "protocol_id": 1}, 404, "no participant with id 99"),
        ({"participant_code": "P01", "protocol_id": 42}, 404, "no protocol with id 42"),
        ({"protocol_id": 1}, 422, "exactly one of participant_id and participant_code"),
        ({"participant_code": "P01"}, 422, "protocol_id: Field required"),
    ],
)
def test_bad_session_requests_write_nothing(
    app_client: Any, engine: Any, body: dict[str, Any], status: int, message: str
) -> None:
    participant(app_client, "P01")
    protocol(app_client)
    response = app_client.post("/api/sessions", json=body)
    assert response.status_code == status and message in response.json()["detail"]
    assert count(engine, StudySession) == 0 and count(engine, Trial) == 0


# ---------------------------------------------------------------------------- trials


def test_arm_without_a_controller_is_503_and_leaves_the_trial_pending(
    app_client: Any, engine: Any
) -> None:
    session = running_session(app_client)
    trial_id = session["next_trial_id"]
    response = app_client.post(f"/api/trials/{trial_id}/arm")
    assert response.status_code == 503
    assert "without a controller" in response.json()["detail"]
    trial = app_client.get(f"/api/trials/{trial_id}").json()
    assert trial["status"] == "pending" and trial["started_at"] is None
    assert trial["controller_trial_id"] is None


def test_arm_refusals(app_client: Any, engine: Any) -> None:
    session = running_session(app_client)
    first, second = session["trials"][0]["id"], session["trials"][1]["id"]
    assert app_client.post("/api/trials/999/arm").status_code == 404
    bad_source = app_client.post(f"/api/trials/{first}/arm", json={"source": "telepathy"})
    assert bad_source.status_code == 422 and bad_source.json()["detail"].startswith("source:")
    no_model = app_client.post(f"/api/trials/{first}/arm", json={"source": "model"})
    assert no_model.status_code == 422 and "needs a registered model" in no_model.json()["detail"]
    for path in ("/no/such/model.npz", "/etc/shadow"):  # no file-existence oracle either
        missing = app_client.post(f"/api/trials/{first}/arm", json={"model": path})
        assert missing.status_code == 422 and "not a registered model" in missing.json()["detail"]
    set_trial_status(engine, first, TrialStatus.RUNNING)  # as if the controller ran it
    busy = app_client.post(f"/api/trials/{second}/arm")
    assert busy.status_code == 409
    assert busy.json()["detail"] == f"trial {first} (slot 0) is running: end or abort it first"
    again = app_client.post(f"/api/trials/{first}/arm")
    assert again.status_code == 409 and "only a pending trial" in again.json()["detail"]
    pause = app_client.post(f"/api/sessions/{session['id']}/pause")
    assert pause.status_code == 409 and "end or abort it" in pause.json()["detail"]
    assert app_client.post(f"/api/trials/{second}/redo").status_code == 409  # has not run


def test_distance_schedule_needs_a_calibrated_surface(app_client: Any) -> None:
    pid = participant(app_client)["id"]
    prot = protocol(app_client, conditions=["T2"], repetitions=1)
    session = app_client.post(
        "/api/sessions", json={"participant_id": pid, "protocol_id": prot["id"]}
    ).json()
    app_client.post(f"/api/sessions/{session['id']}/start")
    response = app_client.post(f"/api/trials/{session['next_trial_id']}/arm")
    assert response.status_code == 422
    assert response.json()["detail"].startswith("surface_x_m: condition 'T2' has a distance")


def test_abort_redo_invalidate_and_notes(app_client: Any, engine: Any) -> None:
    session = running_session(app_client)
    first = session["trials"][0]["id"]
    set_trial_status(engine, first, TrialStatus.RUNNING)
    # No controller runs it, so the recorder finishes it as aborted (samples it has are kept).
    aborted = app_client.post(f"/api/trials/{first}/abort", json={"reason": "dropped the drill"})
    assert aborted.status_code == 200, aborted.text
    assert aborted.json()["status"] == "aborted" and aborted.json()["ended_at"] is not None
    assert app_client.post(f"/api/trials/{first}/abort").status_code == 409
    redo = app_client.post(f"/api/trials/{first}/redo", json={"reason": "dropped the drill"})
    assert redo.status_code == 201
    new = redo.json()
    assert (new["slot"], new["attempt"], new["status"], new["latest"]) == (0, 2, "pending", True)
    old = app_client.get(f"/api/trials/{first}").json()
    assert old["status"] == "aborted" and old["invalid"] is True and old["latest"] is False
    assert old["invalid_reason"] == "redone: dropped the drill"
    stale = app_client.post(f"/api/trials/{first}/redo")
    assert stale.status_code == 409 and "newest attempt" in stale.json()["detail"]
    assert app_client.post(f"/api/trials/{first}/arm").status_code == 409
    detail = app_client.get(f"/api/sessions/{session['id']}").json()
    assert detail["next_trial_id"] == new["id"] and detail["current_slot"] == 0
    second = session["trials"][1]["id"]
    no_reason = app_client.post(f"/api/trials/{second}/invalidate", json={})
    assert no_reason.status_code == 422 and no_reason.json()["detail"].startswith("reason:")
    marked = app_client.post(f"/api/trials/{second}/invalidate", json={"reason": "sensor off"})
    assert marked.json()["invalid"] is True
    half = app_client.patch(f"/api/trials/{second}", json={"invalid": True})
    assert half.status_code == 422 and "invalid_reason" in half.json()["detail"]
    noted = app_client.patch(f"/api/trials/{second}", json={"notes": "loud room"})
    assert noted.json()["notes"] == "loud room" and noted.json()["invalid"] is True
    cleared = app_client.patch(f"/api/trials/{second}", json={"invalid": False}).json()
    assert cleared["invalid"] is False and cleared["invalid_reason"] is None
    with Session(engine) as s:
        texts = list(s.scalars(select(Event.text).where(Event.trial_id == first)))
    assert "abort" in texts and "redo" in texts
    listed = app_client.get("/api/trials", params={"session_id": session["id"]}).json()
    assert listed["count"] == 7 and sum(t["latest"] for t in listed["data"]) == 6
    samples = app_client.get(f"/api/trials/{first}/samples", params={"fields": "t_s,bogus"})
    assert samples.status_code == 422 and "bogus" in samples.json()["detail"]
    empty = app_client.get(f"/api/trials/{first}/samples").json()
    assert empty["n_samples"] == 0 and empty["columns"]["seq"] == []


def test_controller_commands_without_a_controller_are_503(app_client: Any) -> None:
    for path in ("/api/controller/estop", "/api/controller/reset", "/api/controller/tare"):
        response = app_client.post(path)
        assert response.status_code == 503, path
        assert "without a controller" in response.json()["detail"]
    state = app_client.get("/api/controller").json()
    assert state["supervisor"]["state"] == "disabled" and state["reachable"] is False
    assert state["config"] is None  # no controller: no configuration it runs with
    assert app_client.post("/api/controller/restart").status_code == 409


# ---------------------------------------------------------------------------- websockets


def test_operator_socket_needs_the_token(app_client: Any) -> None:
    with app_client.websocket_connect("/ws/operator?token=wrong") as ws:
        assert ws.receive_json() == {"type": "error", "detail": "invalid operator token"}
    with app_client.websocket_connect(f"/ws/operator?token={TOKEN}") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello"
        assert hello["state"]["controller"]["supervisor"]["state"] == "disabled"
        ws.send_json({"type": "ping"})
        assert _next(ws, "pong")["type"] == "pong"
    with app_client.websocket_connect("/ws/operator") as ws:
        ws.send_json({"type": "auth", "token": TOKEN})
        assert ws.receive_json()["type"] == "hello"


def test_sockets_follow_the_session(app_client: Any) -> None:
    with (
        app_client.websocket_connect(f"/ws/operator?token={TOKEN}") as operator,
        app_client.websocket_connect("/ws/prompt") as prompt,
    ):
        assert operator.receive_json()["type"] == "hello"
        assert prompt.receive_json()["screen"] == "waiting"
        session = running_session(app_client)
        paused = app_client.post(f"/api/sessions/{session['id']}/pause")
        assert paused.status_code == 200
        shown = _next(prompt, "prompt", lambda m: m["screen"] == "paused")
        assert shown["title"] == "Paused" and shown["trial"] == {"number": 1, "of": 6}
        prompt.send_json({"type": "ack", "id": shown["id"]})
        update = _next(operator, "session", lambda m: m["session"]["status"] == "paused")
        assert update["session"]["participant_code"] == "P01"  # the operator sees who it is
        state = _next(operator, "state")
        assert state["session"]["id"] == session["id"] and state["prompt"]["screen"] == "paused"


def _next(ws: Any, kind: str, where: Any = None, limit: int = 200) -> dict[str, Any]:
    for _ in range(limit):
        message = ws.receive_json()
        if message.get("type") == kind and (where is None or where(message)):
            return message
    raise AssertionError(f"no {kind} message")


def test_json_safe_turns_non_finite_numbers_into_null() -> None:
    from server.messages import json_safe

    doc = {"a": float("nan"), "b": [1.5, float("inf"), {"c": -float("inf")}], "d": "x", "e": 2}
    assert json_safe(doc) == {"a": None, "b": [1.5, None, {"c": None}], "d": "x", "e": 2}
