"""End to end: a real `phrilab serve` (uvicorn in a subprocess) with its real controller process
(sim robot, fast participant, time scale 4), on SQLite and PostgreSQL: a session with abort and
redo, the export re-read, kill -9 of the server mid-trial, a controller that dies.

The stored samples are checked against the controller's own durable trial log (a second,
independent copy of every record: DATA/trials/trial-<id>-*.phtrial), bit for bit.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from processes import start_session
from sqlalchemy.orm import Session

from controller.trialfile import read_trial
from controller.triallog import find_log
from server.samples import load_samples, sample_gaps

pytestmark = pytest.mark.slow

FINISHED = ("completed", "aborted", "faulted")


def wait_trial(
    client: Any, trial_id: int, statuses: tuple[str, ...], timeout_s: float = 30.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        trial = client.get(f"/api/trials/{trial_id}").json()
        if trial["status"] in statuses:
            return trial
        if time.monotonic() > deadline:
            raise AssertionError(f"trial {trial_id} stayed {trial['status']}")
        time.sleep(0.05)


def wait_phase(client: Any, phases: tuple[str, ...], timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        live = client.get("/api/controller").json()["live"]
        if live["phase"] in phases:
            return live
        if time.monotonic() > deadline:
            raise AssertionError(f"the controller stayed in {live['phase']}")
        time.sleep(0.01)


def logged_records(data_dir: Any, trial_id: int, timeout_s: float = 5.0) -> np.ndarray:
    """The trial's records in the controller's trial log, once the log has its last one."""
    deadline = time.monotonic() + timeout_s
    while True:
        path = find_log(data_dir / "trials", trial_id)
        if path is not None:
            logged = read_trial(path).records
            logged = logged[logged["trial_id"] == trial_id]
            end = np.flatnonzero(logged["phase"] >= 7)
            if end.size:
                return logged[: end[0] + 1]
        assert time.monotonic() < deadline, f"trial {trial_id}: the trial log is not finished"
        time.sleep(0.05)


def check_samples(engine: Any, data_dir: Any, trial_id: int) -> np.ndarray:
    """The trial's stored samples: continuous, and exactly the controller's trial log."""
    with Session(engine) as s:
        got = load_samples(s, trial_id)
        gaps = sample_gaps(s, trial_id)
    assert len(got) > 100 and not gaps
    assert np.all(np.diff(got["seq"].astype(np.int64)) == 1), "sequence not continuous"
    assert np.all(got["trial_id"] == trial_id)
    logged = logged_records(data_dir, trial_id)
    assert len(got) == len(logged), (
        trial_id,
        len(got),
        len(logged),
        got["seq"][[0, -1]],
        logged["seq"][[0, -1]],
        got["phase"][-3:],
        logged["phase"][-3:],
    )
    assert got.tobytes() == logged.tobytes()
    return got


@pytest.mark.timeout(240)
def test_a_study_session_end_to_end(
    db_url: str, engine: Any, tmp_path: Any, serve_process: Callable[..., Any]
) -> None:
    server = serve_process(db_url)
    client = server.client()
    session = start_session(client, ["C1", "C2", "C3"])
    sid = session["id"]
    slots = {t["slot"]: t["id"] for t in session["trials"]}

    # Slot 0: armed (START), run by the simulated participant to the end.
    armed = client.post(f"/api/trials/{slots[0]}/arm")
    assert armed.status_code == 200, armed.text
    assert armed.json()["status"] == "armed" and armed.json()["controller_trial_id"] == slots[0]
    busy = client.post(f"/api/trials/{slots[1]}/arm")  # arming while a trial runs
    assert busy.status_code == 409 and "end or abort it first" in busy.json()["detail"]
    done = wait_trial(client, slots[0], FINISHED)
    assert done["status"] == "completed" and done["n_gaps"] == 0
    samples = check_samples(engine, server.data_dir, slots[0])
    assert done["n_samples"] == len(samples)
    assert set(np.unique(samples["phase"])) >= {2, 3, 4, 5, 6, 7}  # START to done
    detail = client.get(f"/api/trials/{slots[0]}").json()
    assert {lab["subtask"] for lab in detail["labels"]} == {"driving", "contact"}
    assert detail["surface_x_m"] == pytest.approx(0.20, abs=0.01)  # the sim's workpiece
    phases = [
        e["text"]
        for e in client.get(f"/api/trials/{slots[0]}/events").json()["data"]
        if e["kind"] == "phase"
    ]
    assert phases[0] == "armed" and phases[-1].startswith("done")

    # Slot 1: aborted while the participant drives; then redone, and the redo completes.
    client.post(f"/api/trials/{slots[1]}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact"))
    aborted = client.post(f"/api/trials/{slots[1]}/abort", json={"reason": "test abort"})
    assert aborted.status_code == 200 and aborted.json()["status"] == "aborted", aborted.text
    check_samples(engine, server.data_dir, slots[1])
    redo = client.post(f"/api/trials/{slots[1]}/redo", json={"reason": "aborted"})
    assert redo.status_code == 201
    second = redo.json()
    assert (second["slot"], second["attempt"]) == (1, 2)
    kept = client.get(f"/api/trials/{slots[1]}").json()
    assert kept["status"] == "aborted" and kept["invalid"] and kept["n_samples"] > 0
    client.post(f"/api/trials/{second['id']}/arm").raise_for_status()
    assert wait_trial(client, second["id"], FINISHED)["status"] == "completed"
    check_samples(engine, server.data_dir, second["id"])

    # Slot 2 ends the session: every slot has a valid, completed attempt.
    state = client.get(f"/api/sessions/{sid}").json()
    assert state["next_trial_id"] == slots[2] and state["n_completed"] == 2
    client.post(f"/api/trials/{slots[2]}/arm").raise_for_status()
    assert wait_trial(client, slots[2], FINISHED)["status"] == "completed"
    check_samples(engine, server.data_dir, slots[2])
    final = client.get(f"/api/sessions/{sid}").json()
    assert final["status"] == "completed" and final["n_completed"] == 3
    assert [(t["slot"], t["attempt"], t["status"]) for t in final["trials"]] == [
        (0, 1, "completed"),
        (1, 1, "aborted"),
        (1, 2, "completed"),
        (2, 1, "completed"),
    ]

    # The export (server/routes/export.py), re-read with plain sqlite3.
    exported = client.get("/api/export", params={"format": "sqlite", "session": sid})
    assert exported.status_code == 200, exported.text
    path = tmp_path / "export.sqlite"
    path.write_bytes(exported.content)
    with contextlib.closing(sqlite3.connect(path)) as db:
        statuses = db.execute("SELECT id, status FROM trials ORDER BY slot, attempt").fetchall()
        assert statuses == [(t["id"], t["status"]) for t in final["trials"]]
        rows = db.execute(
            "SELECT seq, f_h_n, phase FROM samples WHERE trial_id = ? ORDER BY seq", (slots[0],)
        ).fetchall()
    assert [r[0] for r in rows] == samples["seq"].tolist()
    assert [r[1] for r in rows] == samples["f_h_n"].tolist()
    assert [r[2] for r in rows] == samples["phase"].tolist()

    # The safe shutdown: Ctrl-C stops the controller first, then the server; exit code 0.
    ctl_pid = client.get("/api/controller").json()["supervisor"]["pid"]
    assert server.signal(signal.SIGINT) == 0
    with pytest.raises(ProcessLookupError):
        os.kill(ctl_pid, 0)


@pytest.mark.timeout(240)
def test_kill_9_of_the_server_mid_trial_loses_no_sample(
    db_url: str, engine: Any, serve_process: Callable[..., Any]
) -> None:
    server = serve_process(db_url)
    client = server.client()
    session = start_session(client, ["C2"], repetitions=2)
    trial_id = session["next_trial_id"]
    ctl_pid = client.get("/api/controller").json()["supervisor"]["pid"]
    client.post(f"/api/trials/{trial_id}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact", "target"))  # mid-trial
    # The reader sees Driving first; the writer marks the trial running a moment later.
    before = wait_trial(client, trial_id, ("running",), timeout_s=5.0)
    server.kill()  # no shutdown, no flush: the recorder's unwritten chunk is gone
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:  # the controller follows (death signal): a safe stop
        try:
            os.kill(ctl_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the controller outlived its server")

    server.start()
    client = server.client()
    after = wait_trial(client, trial_id, FINISHED)
    assert after["status"] == "aborted"  # the controller aborted it when the server died
    samples = check_samples(engine, server.data_dir, trial_id)
    assert after["n_samples"] == len(samples) > before["n_samples"]
    texts = [e["text"] for e in client.get(f"/api/trials/{trial_id}/events").json()["data"]]
    assert any(t.startswith("recovered ") for t in texts)
    resumed = client.get(f"/api/sessions/{session['id']}").json()
    assert resumed["status"] == "running" and resumed["current_slot"] == 0  # where it was
    redo = client.post(f"/api/trials/{trial_id}/redo").json()
    client.post(f"/api/trials/{redo['id']}/arm").raise_for_status()
    assert wait_trial(client, redo["id"], FINISHED)["status"] == "completed"


@pytest.mark.timeout(240)
def test_a_dead_controller_faults_its_trial_and_is_restarted(
    tmp_path: Any, serve_process: Callable[..., Any]
) -> None:
    server = serve_process()
    client = server.client()
    session = start_session(client, ["C1"], repetitions=2)
    first, second = (t["id"] for t in session["trials"])
    old_pid = client.get("/api/controller").json()["supervisor"]["pid"]
    client.post(f"/api/trials/{first}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact"))
    os.kill(old_pid, signal.SIGKILL)
    faulted = wait_trial(client, first, FINISHED)
    assert faulted["status"] == "faulted" and faulted["n_samples"] > 0
    deadline = time.monotonic() + 30
    while True:
        state = server.wait_controller()
        if state["supervisor"]["pid"] not in (None, old_pid) and state["live"]["writer_alive"]:
            break
        assert time.monotonic() < deadline, state
        time.sleep(0.1)
    assert state["supervisor"]["state"] == "running" and state["supervisor"]["restarts"] == 1
    assert "SIGKILL" in state["supervisor"]["last_exit"]
    client.post(f"/api/trials/{second}/arm").raise_for_status()
    assert wait_trial(client, second, FINISHED)["status"] == "completed"


@pytest.mark.timeout(240)
def test_arming_sends_the_active_registered_model(serve_process: Callable[..., Any]) -> None:
    from controller.mlp import encode_model

    rng = np.random.default_rng(3)
    sizes = [180, 16, 3]
    data = encode_model(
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
    server = serve_process()
    client = server.client()
    made = client.post(
        "/api/models",
        params={"name": "tiny"},
        content=data,
        headers={"content-type": "application/octet-stream"},
    )
    assert made.status_code in (200, 201), made.text
    model = made.json()
    gate = {"reason": "a random net: the arm path is what is tested"}
    client.post(f"/api/models/{model['id']}/activate", json=gate).raise_for_status()
    session = start_session(client, ["C1"], repetitions=2)
    first, second = (t["id"] for t in session["trials"])

    armed = client.post(f"/api/trials/{first}/arm")
    assert armed.status_code == 200, armed.text
    assert armed.json()["model_id"] == model["id"]
    assert armed.json()["model_sha256"] == model["sha256"]
    deadline = time.monotonic() + 10
    while True:  # the controller's own status says what it runs
        status = client.get("/api/controller").json()["status"]
        if status["trial_id"] == first:
            break
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert status["source"] == "model" and status["model"]["sha256"] == model["sha256"]
    client.post(f"/api/trials/{first}/abort").raise_for_status()
    assert wait_trial(client, first, FINISHED)["status"] == "aborted"

    oracle = client.post(f"/api/trials/{second}/arm", json={"source": "oracle"}).json()
    assert oracle["model_id"] is None and oracle["model_sha256"] is None
    assert wait_trial(client, second, FINISHED)["status"] == "completed"
