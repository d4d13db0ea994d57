"""Storage faults mid-trial with the real server and controller processes (issue 15, failures
1 and 2): the data directory on a small tmpfs the test mounts fills up, is remounted
read-only, and its SQLite database is held under an exclusive lock, each during a trial.
Each time the trial ends with the controller's own outcome as soon as storage is back (never
stuck `running`), the console's storage state says so while it is down, every sample in the
controller's trial log is stored, and the next trial arms. Stopped while read-only, the
controller still releases its stream (no /dev/shm segment left).

Needs root for `mount` (the suite runs as root); skipped with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import sqlite3
import stat
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from processes import start_session, wait_for
from sqlalchemy import create_engine
from sqlalchemy.orm import Session
from test_api_e2e import FINISHED, wait_phase
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from controller.stream import SHM_DIR, stream_name
from controller.trialfile import read_trial
from controller.triallog import find_log
from server.samples import load_samples, sample_gaps

pytestmark = pytest.mark.slow

TMPFS_MB = 24


def _mount(*args: str) -> None:
    subprocess.run(["mount", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A TMPFS_MB tmpfs at tmp_path/mnt, unmounted (with any bind on it) afterwards."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    try:
        _mount("-t", "tmpfs", "-o", f"size={TMPFS_MB}m", "tmpfs", str(mnt))
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN): {exc}")
    try:
        yield mnt
    finally:
        for _ in range(3):  # the read-only bind, then the tmpfs; lazily if still busy
            if subprocess.run(["umount", str(mnt)], capture_output=True).returncode:
                if subprocess.run(["umount", "-l", str(mnt)], capture_output=True).returncode:
                    break


def storage(client: Any) -> dict[str, Any]:
    return client.get("/api/controller").json()["recorder"]["storage"]  # type: ignore[no-any-return]


def controller_done(client: Any) -> bool:
    """The controller has no trial running any more (its own view, not the database's)."""
    phase = client.get("/api/controller").json()["live"]["phase"]
    return phase in ("none", "done", "aborted", "faulted")


def logged(data_dir: Path, trial_id: int) -> np.ndarray:
    """What the controller's trial log holds of the trial (all of it, or what it could write)."""
    path = find_log(data_dir / "trials", trial_id)
    assert path is not None, f"no trial log for trial {trial_id}"
    records = read_trial(path).records
    return records[records["trial_id"] == trial_id]


def stored(db: Path, trial_id: int) -> tuple[np.ndarray, int]:
    engine = create_engine(f"sqlite:///{db}")
    try:
        with Session(engine) as s:
            return load_samples(s, trial_id), len(sample_gaps(s, trial_id))
    finally:
        engine.dispose()


def every_logged_sample_stored(data_dir: Path, trial_id: int) -> tuple[int, int]:
    """(stored, logged): the stored samples are continuous and hold every record of the
    trial log (the log may lack what the controller could not write: a full disk)."""
    got, gaps = stored(data_dir / "phrilab.db", trial_id)
    assert gaps == 0 and len(got) > 100
    assert np.all(np.diff(got["seq"].astype(np.int64)) == 1), "sequence not continuous"
    log = logged(data_dir, trial_id)
    at = np.searchsorted(got["seq"], log["seq"])
    assert np.all(got["seq"][np.minimum(at, len(got) - 1)] == log["seq"]), "a sample lost"
    assert got[at].tobytes() == log.tobytes()
    return len(got), len(log)


def secrets_kept(server: Any, client: Any) -> None:
    """The token is in no log line (uvicorn logs the WebSocket's URL under -v) and not in the
    controller's environment; the data directory is the owner's only."""
    with ws_connect(f"ws://127.0.0.1:{server.port}/ws/operator?token={server.token}") as ws:
        ws.recv(timeout=10)
    pid = client.get("/api/controller").json()["supervisor"]["pid"]
    environ = Path(f"/proc/{pid}/environ").read_bytes()
    assert server.token.encode() not in environ
    time.sleep(0.5)
    logs = server.err_path.read_text()  # the log; stdout's banner hands the operator the token
    assert "/ws/operator?token=[redacted]" in logs, logs[-2000:]
    assert server.token not in logs, logs[-2000:]
    assert stat.S_IMODE(server.data_dir.stat().st_mode) == 0o700


def live_view_needs_the_token(server: Any, client: Any) -> None:
    """viser listens on loopback only; through /live/ nothing without the token, with it the
    page and the scene's stream."""
    listening = [
        line.split()
        for line in Path("/proc/net/tcp").read_text().splitlines()[1:]
        if line.split()[3] == "0A"  # LISTEN
    ]
    addresses = subprocess.run(["hostname", "-I"], capture_output=True, text=True).stdout.split()
    base = f"ws://127.0.0.1:{server.port}/live/"
    assert client.get("/live/", headers={"Authorization": ""}).status_code == 401
    anonymous = httpx.get(f"http://127.0.0.1:{server.port}/live/", timeout=30)
    assert anonymous.status_code == 401 and "<html" not in anonymous.text.lower()
    with pytest.raises(InvalidStatus) as refused:  # closed before the handshake: 403
        ws_connect(base, subprotocols=["viser-v1.1.1"])  # type: ignore[list-item]
    assert refused.value.response.status_code == 403
    page = httpx.get(f"http://127.0.0.1:{server.port}/live/?token={server.token}", timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()[:2000]
    with ws_connect(
        f"{base}?token={server.token}",
        subprotocols=["viser-v1.1.1"],
        max_size=None,  # type: ignore[list-item]
    ) as ws:
        assert len(ws.recv(timeout=20)) > 0  # the scene's first message
    viser_port = next(
        int(f[1].split(":")[1], 16)
        for f in listening
        if f[1].split(":")[0] == "0100007F" and int(f[1].split(":")[1], 16) != server.port
    )
    for address in addresses:
        if ":" in address or address.startswith("127."):
            continue
        with pytest.raises(OSError), socket.create_connection((address, viser_port), 2):
            pass  # refused: viser is not on the network


def fill(path: Path) -> None:
    """Write zeros to `path` until the file system is full."""
    block = b"\0" * (1 << 20)
    with open(path, "wb") as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(block)
                f.flush()


def ends_as(client: Any, trial_id: int, timeout_s: float = 20.0) -> dict[str, Any]:
    def finished() -> dict[str, Any] | None:
        trial = client.get(f"/api/trials/{trial_id}").json()
        return trial if trial["status"] in FINISHED else None

    return wait_for(finished, timeout_s, f"trial {trial_id} to end")  # type: ignore[no-any-return]


@pytest.mark.timeout(240)
def test_storage_faults_mid_trial_strand_no_trial(
    tmpfs: Path, serve_process: Callable[..., Any]
) -> None:
    data_dir = tmpfs / "data"
    extra = ["--sim-participant", "fast", "--time-scale", "4", "--no-realtime", "-v"]
    with socket.socket() as probe:  # a free port for viser (tests run side by side)
        probe.bind(("127.0.0.1", 0))
        extra += ["--viser-port", str(probe.getsockname()[1])]
    server = serve_process(data_dir=data_dir, extra=extra)
    client = server.client()
    secrets_kept(server, client)
    live_view_needs_the_token(server, client)
    session = start_session(client, ["C1"], repetitions=4)
    slots = {t["slot"]: t["id"] for t in session["trials"]}
    figures: dict[str, Any] = {}

    # 1. Disk full during Driving: the controller faults its trial (its log cannot grow);
    # the database cannot take the finish until space is freed, then has the fault.
    client.post(f"/api/trials/{slots[0]}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact"))
    ballast = tmpfs / "ballast"
    fill(ballast)
    wait_for(lambda: not storage(client)["ok"], 20.0, "the storage state to say down")
    wait_for(lambda: controller_done(client), 20.0, "the controller to end its trial")
    time.sleep(1.0)
    assert client.get(f"/api/trials/{slots[0]}").json()["status"] == "running"  # not yet
    ballast.unlink()
    trial = ends_as(client, slots[0])
    assert trial["status"] == "faulted", trial
    events = client.get(f"/api/trials/{slots[0]}/events").json()["data"]
    assert any("space" in e["text"].lower() for e in events), events
    wait_for(lambda: storage(client)["ok"], 10.0, "the storage state to say up")
    figures["disk full"] = every_logged_sample_stored(data_dir, slots[0])

    # 2. Read-only data directory: the export says 503, the trial ends once it is writable.
    client.post(f"/api/trials/{slots[1]}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact"))
    _mount("--bind", str(tmpfs), str(tmpfs))
    _mount("-o", "remount,bind,ro", str(tmpfs))
    try:
        export = client.get("/api/export", params={"format": "sqlite"})
        assert export.status_code in (503, 507), (export.status_code, export.text)
        assert "data directory" in export.json()["detail"] or "disk" in export.json()["detail"]
        wait_for(lambda: controller_done(client), 30.0, "the controller to end its trial")
        time.sleep(1.0)
    finally:
        subprocess.run(["umount", str(tmpfs)], check=True, timeout=10)
    trial = ends_as(client, slots[1])
    assert trial["status"] == "completed", trial
    figures["read-only"] = every_logged_sample_stored(data_dir, slots[1])

    # 3. An exclusive lock on the database held across the trial's end.
    client.post(f"/api/trials/{slots[2]}/arm").raise_for_status()
    wait_phase(client, ("driving", "contact"))
    lock = sqlite3.connect(data_dir / "phrilab.db", timeout=10, isolation_level=None)
    try:
        lock.execute("BEGIN EXCLUSIVE")
        wait_for(lambda: controller_done(client), 30.0, "the controller to end its trial")
        # A blocked write fails after SQLite's busy timeout (server.db, 5 s); then it shows.
        wait_for(lambda: not storage(client)["ok"], 20.0, "the storage to be reported down")
    finally:
        lock.execute("ROLLBACK")
        lock.close()
    trial = ends_as(client, slots[2])
    assert trial["status"] == "completed", trial
    figures["locked"] = every_logged_sample_stored(data_dir, slots[2])
    assert client.post(f"/api/trials/{slots[3]}/arm").status_code == 200  # nothing stranded
    print("stored/logged samples:", figures)
    for path in [data_dir / "phrilab.db", *(data_dir / "trials").glob("*.phtrial")]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path

    # 4. Stopped while the data directory is read-only: the controller still lets go of
    # its stream (the safe stop's steps each run).
    segment = SHM_DIR / stream_name(data_dir)
    assert segment.exists()
    _mount("--bind", str(tmpfs), str(tmpfs))
    _mount("-o", "remount,bind,ro", str(tmpfs))
    server.signal(signal.SIGINT, timeout_s=30.0)
    assert not segment.exists(), "the controller left its stream segment behind"
