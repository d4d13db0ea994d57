"""Shared helpers for tests that run real processes: waiting, a controller subprocess, a
session started on a running `phrilab serve`."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from benchmarks import stop_process
from controller.channel import ChannelClient


def wait_for(predicate: Callable[[], Any], timeout_s: float = 20.0, what: str = "it") -> Any:
    """The predicate's first truthy value, polled; AssertionError after timeout_s."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@contextlib.contextmanager
def controller_process(data_dir: Path, *extra: str) -> Iterator[subprocess.Popen[bytes]]:
    """`phrilab controller` on data_dir (simulated fast participant, time scale 4 unless a
    robot is given), answering on its channel; if still running afterwards, stopped with
    SIGTERM, which must exit cleanly (a test that killed it checks its own exit). Its
    stderr goes to DATA-controller.log beside the data dir."""
    log_path = data_dir.parent / f"{data_dir.name}-controller.log"
    scale = [] if "--robot" in extra else ["--time-scale", "4"]
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "phrilab",
                "controller",
                "--data-dir",
                str(data_dir),
                "--sim-participant",
                "fast",
                *scale,
                *extra,
            ],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
    try:
        client = ChannelClient(data_dir)

        def up() -> bool:
            if client.answers():
                return True
            assert proc.poll() is None, log_path.read_text()
            return False

        wait_for(up, 30.0, "the controller to answer")
        client.close()
        yield proc
    finally:
        if proc.poll() is None:  # still running: stop it here, and it must stop cleanly
            code = stop_process(proc, signal.SIGTERM, timeout_s=15)
            assert code in (0, -signal.SIGTERM), log_path.read_text()


def start_session(client: Any, conditions: list[str], repetitions: int = 1) -> dict[str, Any]:
    """Participant P01, a protocol of `conditions`, its session started: the session."""
    made = client.post(
        "/api/participants", json={"code": "P01", "age": 29, "consented_at": "2025-05-01T08:00:00Z"}
    )
    assert made.status_code == 201, made.text
    prot = client.post(
        "/api/protocols",
        json={"name": "e2e", "conditions": conditions, "repetitions": repetitions, "seed": 11},
    )
    assert prot.status_code == 201, prot.text
    session = client.post(
        "/api/sessions", json={"participant_code": "P01", "protocol_id": prot.json()["id"]}
    )
    assert session.status_code == 201, session.text
    started = client.post(f"/api/sessions/{session.json()['id']}/start")
    assert started.status_code == 200, started.text
    return started.json()  # type: ignore[no-any-return]
