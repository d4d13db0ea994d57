"""`phrilab serve` as a user runs it: migrations, the printed URLs and token, the loopback
default, a clean shutdown on Ctrl-C and on SIGTERM (controller first), and its errors."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from controller.stream import segment_path, stream_name
from server.migrate import current, head
from server.settings import sqlite_url

pytestmark = pytest.mark.slow


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _outside_address() -> str | None:
    """An address of this host that is not loopback, if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))  # TEST-NET: nothing is sent, a route is chosen
        except OSError:
            return None
        address = str(probe.getsockname()[0])
    return None if address.startswith("127.") else address


@pytest.mark.timeout(120)
def test_serve_prints_urls_and_stops_the_controller_first_on_ctrl_c(
    serve_process: Callable[..., Any],
) -> None:
    server = serve_process()
    out = server.output()
    assert f"operator console  http://127.0.0.1:{server.port}/?token={server.token}" in out
    assert f"prompt page       http://127.0.0.1:{server.port}/prompt" in out
    assert f"http://127.0.0.1:{server.port}/docs" in out
    assert "sim robot at 500 Hz, time scale 4: running (pid" in out
    assert current(sqlite_url(server.data_dir / "phrilab.db")) == head()  # migrated
    state = server.client().get("/api/controller").json()
    ctl_pid = state["supervisor"]["pid"]
    assert state["status"]["rate_hz"] == 500 and state["reachable"]
    address = _outside_address()
    if address is not None:  # loopback only by default: another interface gets no answer
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"http://{address}:{server.port}/api/health", timeout=2)
    assert server.signal(signal.SIGINT) == 0
    assert _gone(ctl_pid)
    assert not segment_path(stream_name(server.data_dir)).exists()  # closed cleanly
    assert server.output().rstrip().endswith("phrilab serve: stopped")
    log = (server.data_dir / "logs" / "controller.log").read_text()
    assert "phrilab controller: robot sim, 500 Hz" in log


@pytest.mark.timeout(120)
def test_serve_generates_a_token_and_stops_on_sigterm(serve_process: Callable[..., Any]) -> None:
    server = serve_process(start=False, token=None)
    server.token = None
    server.start(wait_controller=False)
    match = re.search(r"\?token=([A-Za-z0-9_-]{20,})", server.output())
    assert match, server.output()
    server.token = match.group(1)
    server.wait_controller()
    assert server.client().get("/api/participants").status_code == 200
    bad = httpx.get(server.base_url + "/api/participants", headers={"Authorization": "Bearer x"})
    assert bad.status_code == 401
    ctl_pid = server.client().get("/api/controller").json()["supervisor"]["pid"]
    assert server.signal(signal.SIGTERM) == 0
    assert _gone(ctl_pid)


@pytest.mark.timeout(60)
def test_serve_refuses_a_busy_port_and_bad_settings(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "phrilab",
                "serve",
                "--port",
                str(port),
                "--data-dir",
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    assert done.returncode == 2
    assert f"phrilab serve: error: port {port} on 127.0.0.1 is in use" in done.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "phrilab", "serve", "--rate", "750", "--data-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "rate_hz must be 500 or 1000" in bad.stderr
    with socket.socket() as closed:  # a port nobody listens on
        closed.bind(("127.0.0.1", 0))
        dead = f"postgresql://nobody@127.0.0.1:{closed.getsockname()[1]}/phrilab"
    no_db = subprocess.run(
        [
            sys.executable,
            "-m",
            "phrilab",
            "serve",
            "--database-url",
            dead,
            "--data-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert no_db.returncode == 2 and "phrilab serve: error: cannot open the database" in (
        no_db.stderr
    )
