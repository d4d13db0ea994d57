"""What the operator must be able to trust (issue 14), through the API without a controller:
the subtask source recorded at arm and the oracle refused off the simulation, an aborted
trial's metrics refused as incomplete, and slots re-queued by the protocol's rule."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy.orm import Session
from test_api import AUTH, TOKEN, app_client, participant, protocol, set_trial_status

from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import TrialPhase, empty_records
from server.models import TrialStatus
from server.samples import append_samples

__all__ = ["app_client"]  # the fixture, used by name


def drilled(trial_id: int, depth_mm: float, phase_end: TrialPhase) -> np.ndarray:
    """A trial's records at 500 Hz: idle, driving, contact down to depth_mm, then phase_end."""
    n = 300
    rec = empty_records(n)
    rec["seq"] = np.arange(n)
    rec["t_s"] = np.arange(n) / 500.0
    rec["trial_id"] = trial_id
    rec["truth"] = IDLE
    rec["truth"][50:150] = DRIVING
    rec["truth"][150:] = CONTACT
    rec["label"] = rec["truth"]
    rec["phase"] = TrialPhase.ARMED
    rec["phase"][50:150] = TrialPhase.DRIVING
    rec["phase"][150:] = TrialPhase.CONTACT
    rec["phase"][-5:] = phase_end
    rec["depth_m"][150:] = np.linspace(0.0, depth_mm / 1000, n - 150)
    rec["f_h_n"] = 5.0
    rec["f_int_n"][150:] = 20.0
    rec["v_mps"][50:] = 0.002
    return rec


def session_with(client: Any, code: str, **protocol_fields: Any) -> dict[str, Any]:
    pid = participant(client, code)["id"]
    prot = protocol(client, name=f"study-{code}", repetitions=1, **protocol_fields)
    made = client.post("/api/sessions", json={"participant_id": pid, "protocol_id": prot["id"]})
    assert made.status_code == 201, made.text
    started = client.post(f"/api/sessions/{made.json()['id']}/start")
    assert started.status_code == 200, started.text
    return started.json()


def abort_with_samples(client: Any, engine: Any, trial_id: int, depth_mm: float) -> dict:
    set_trial_status(engine, trial_id, TrialStatus.RUNNING)
    with Session(engine) as s, s.begin():
        append_samples(s, trial_id, drilled(trial_id, depth_mm, TrialPhase.ABORTED))
    aborted = client.post(f"/api/trials/{trial_id}/abort", json={"reason": "drill slipped"})
    assert aborted.status_code == 200, aborted.text
    return aborted.json()


def test_an_aborted_trial_is_incomplete_and_its_slot_runs_next(
    app_client: Any, engine: Any
) -> None:
    session = session_with(app_client, "P01")
    first = session["next_trial_id"]
    trial = abort_with_samples(app_client, engine, first, 4.6)
    assert trial["status"] == "aborted"
    assert trial["incomplete_reason"] == "aborted: drill slipped (deepest 4.6 of 5.0 mm)"
    assert trial["max_depth_m"] == pytest.approx(0.0046)
    # Its ABORTED phase (numerically above TARGET) once passed for "reached the target".
    metrics = app_client.get(f"/api/trials/{first}/metrics")
    assert metrics.status_code == 409, metrics.text
    assert "never reached the target depth (aborted: drill slipped" in metrics.json()["detail"]
    # The slot has no valid attempt: re-queued right away (rule `next`, the default).
    detail = app_client.get(f"/api/sessions/{session['id']}").json()
    assert detail["missing_slots"] == [0, 1, 2] and detail["next_slot"] == 0
    queued = app_client.get(f"/api/trials/{detail['next_trial_id']}").json()
    assert (queued["slot"], queued["attempt"], queued["status"]) == (0, 2, "pending")
    # The operator's Redo takes that re-queued attempt, not a third one.
    redo = app_client.post(f"/api/trials/{first}/redo", json={"reason": "slipped"})
    assert redo.status_code == 201 and redo.json()["id"] == queued["id"]
    # "Mark invalid" on a finished trial queues its new attempt too.
    second = [t for t in detail["trials"] if t["slot"] == 1][0]["id"]
    set_trial_status(engine, second, TrialStatus.COMPLETED)
    marked = app_client.post(f"/api/trials/{second}/invalidate", json={"reason": "sensor off"})
    assert marked.status_code == 200
    after = app_client.get(f"/api/sessions/{session['id']}").json()
    slot1 = sorted((t["attempt"], t["status"]) for t in after["trials"] if t["slot"] == 1)
    assert slot1 == [(1, "completed"), (2, "pending")]


def test_the_end_rule_runs_redone_slots_after_the_others(app_client: Any, engine: Any) -> None:
    session = session_with(app_client, "P02", requeue="end")
    assert app_client.get(f"/api/protocols/{session['protocol_id']}").json()["requeue"] == "end"
    first = session["next_trial_id"]
    abort_with_samples(app_client, engine, first, 1.0)
    detail = app_client.get(f"/api/sessions/{session['id']}").json()
    assert detail["next_slot"] == 1 and detail["missing_slots"] == [0, 1, 2]
    bad = app_client.post(
        "/api/protocols", json={"name": "x", "conditions": ["C1"], "requeue": "later"}
    )
    assert bad.status_code == 422 and bad.json()["detail"].startswith("requeue:")


def test_the_source_is_recorded_and_oracle_is_refused_off_the_simulation(
    engine: Any, db_url: str, tmp_path: Path
) -> None:
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    settings = get_settings(
        data_dir=tmp_path / "data",
        database_url=db_url,
        operator_token=TOKEN,
        station="unit",
        robot="franka://172.16.0.2",  # a real arm: no ground truth
        rate_hz=1000,
        sensors="netft://10.0.0.11,10.0.0.12",
    )
    app = create_app(settings, ServerOptions(controller=False, flush_s=0.05, poll_s=0.005))
    with TestClient(app, raise_server_exceptions=False) as client:
        client.headers.update(AUTH)
        session = session_with(client, "P03")
        trial_id = session["next_trial_id"]
        for body in ({}, {"source": "oracle"}):
            refused = client.post(f"/api/trials/{trial_id}/arm", json=body)
            assert refused.status_code == 422, refused.text
            detail = refused.json()["detail"]
            assert detail.startswith("source: the simulation ground truth (oracle) exists only")
        assert client.get(f"/api/trials/{trial_id}").json()["subtask_source"] is None


def test_the_controller_refuses_oracle_with_a_real_robot() -> None:
    from controller.command_handler import CommandHandler
    from controller.config import ControllerConfig
    from controller.drivers.sim import SimRobot
    from controller.drivers.udp import UdpRobot, parse_udp_url
    from controller.wire.commands import CommandRefused

    handler = CommandHandler.__new__(CommandHandler)  # only its source factory is used
    handler.cfg = ControllerConfig(robot="udp://10.0.0.5:7600")
    handler.robot = UdpRobot(parse_udp_url("udp://10.0.0.5:7600"))  # no state: no STATUS_SIM
    with pytest.raises(CommandRefused, match="is not simulated"):
        handler._prepare_source("oracle", None)
    handler.cfg = ControllerConfig(robot="sim")
    handler.robot = SimRobot()
    assert handler._prepare_source("oracle", None)[0].name == "oracle"


def test_the_prompt_never_shows_a_stale_trial() -> None:
    from server.prompts import ControllerState, PromptHub

    hub = PromptHub()
    hub.update(cause="controller", controller=ControllerState.UP)
    hub.update(cause="arm", session_status="running", trial_number=3, n_trials=6)
    hub.update(cause="phase", phase=int(TrialPhase.CONTACT), depth_m=0.0036)
    assert hub.current.title == "Drill" and hub.current.detail == "3.6 of 5.0 mm"
    # The controller dies mid-trial and comes back: its trial is faulted, not in progress.
    hub.update(cause="controller", controller=ControllerState.DOWN)
    assert hub.current.title == "Please wait"
    hub.update(cause="controller", controller=ControllerState.UP)
    assert (hub.current.screen, hub.current.title) == ("stopped", "Trial stopped")
    hub.update(cause="phase", phase=int(TrialPhase.DONE))
    hub.update(cause="session", session_status="completed")
    assert hub.current.title == "Thank you" and hub.current.trial is None


def test_a_new_session_starts_on_a_clean_prompt(app_client: Any) -> None:
    first = session_with(app_client, "P04")
    app_client.post(f"/api/sessions/{first['id']}/abort", json={"reason": "test"})
    hub = app_client.app.state.station.prompts
    hub.update(cause="phase", phase=int(TrialPhase.DONE))  # the last trial's "Well done"
    assert hub.current.detail.startswith("Trial 1 of 3 done")
    session_with(app_client, "P05")
    assert hub.current.screen == "waiting" and "done" not in hub.current.detail


def test_the_model_gate_refuses_a_weak_model_without_a_reason(app_client: Any, engine: Any) -> None:
    from controller.mlp import encode_model

    rng = np.random.default_rng(5)
    sizes = [180, 16, 3]  # a small random net: under the test app's body limit
    weak = encode_model(
        [
            rng.normal(0, 0.1, (a, b)).astype("f4")
            for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        ],
        [np.zeros(b, "f4") for b in sizes[1:]],
        mean=np.zeros(3),
        std=np.ones(3),
        window=60,
        rate_hz=500.0,
    )
    session = session_with(app_client, "P06")
    held_out = session["next_trial_id"]
    set_trial_status(engine, held_out, TrialStatus.COMPLETED)
    with Session(engine) as s, s.begin():
        append_samples(s, held_out, drilled(held_out, 5.5, TrialPhase.DONE))
    made = app_client.post(
        "/api/models?name=weak",
        content=weak,
        headers={"Content-Type": "application/octet-stream"},
    )
    assert made.status_code == 201, made.text
    model_id = made.json()["id"]
    refused = app_client.post(f"/api/models/{model_id}/activate")
    assert refused.status_code == 409, refused.text
    assert "is below the gate: per-class accuracy idle" in refused.json()["detail"]
    stored = app_client.get(f"/api/models/{model_id}").json()
    assert stored["active"] is False
    evaluation = stored["evaluation"]
    assert evaluation["n_trials"] == 1 and evaluation["trial_keys"] == [f"db:{held_out}"]
    assert set(evaluation["per_class"]) == {"idle", "driving", "contact"}
    assert evaluation["min_class_accuracy"] < evaluation["floor"] == 0.8
    assert {"driving", "contact"} <= set(evaluation["delay_ms"])
    assert isinstance(evaluation["false_transitions"], int)
    reason = {"reason": "pilot: the operator watches the depth"}
    done = app_client.post(f"/api/models/{model_id}/activate", json=reason)
    assert done.status_code == 200, done.text
    assert done.json()["active"] and done.json()["activation_reason"] == reason["reason"]
