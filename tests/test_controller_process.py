"""The real-time controller process with real processes, sockets and shared memory:
a trial end to end, the command channel's validation, and the faults it must survive."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import controller_process, wait_for

from controller.channel import ChannelClient, ChannelError, key_for
from controller.conditions import library
from controller.stream import StreamReader, stream_name
from controller.trialfile import read_trial
from controller.triallog import find_log
from controller.wire import SafetyFlag, TrialPhase
from server.supervisor import ping

pytestmark = pytest.mark.slow

C3 = library()["C3"].to_dict()


def phase_of(client: ChannelClient) -> str:
    return str(client.request("status")["phase"])


def run_trial(client: ChannelClient, trial_id: int, timeout_s: float = 40.0) -> str:
    client.request("arm", trial_id=trial_id, condition=C3, target_depth_m=0.005)
    return str(
        wait_for(
            lambda: (p := phase_of(client)) in ("done", "aborted", "faulted") and p,
            timeout_s,
            f"trial {trial_id} to finish",
        )
    )


def test_a_trial_end_to_end_with_stream_events_and_log(tmp_path: Path) -> None:
    with controller_process(tmp_path):
        reader = StreamReader(stream_name(tmp_path), start="newest")
        with ChannelClient(tmp_path) as client:
            assert run_trial(client, 7) == "done"
            status = client.request("status")
        chunk = reader.read()
        events = reader.read_events().records
    recs = chunk.records
    assert chunk.lost == 0 and chunk.torn == 0
    assert np.all(np.diff(recs["seq"].astype(np.int64)) == 1)  # every cycle, in order
    mine = recs[recs["trial_id"] == 7]
    mine = mine[: int(np.argmax(mine["phase"] >= TrialPhase.DONE)) + 1]  # the trial's records
    phases = [int(p) for p in mine["phase"]]
    seen = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert seen[-5:] == [
        TrialPhase.DRIVING,
        TrialPhase.CONTACT,
        TrialPhase.TARGET,
        TrialPhase.RETRACTED,
        TrialPhase.DONE,
    ]
    assert mine["alpha"].min() == pytest.approx(0.85)  # C3 ramps alpha at Contact
    phase_events = [int(e["code"]) for e in events if e["kind"] == 1]
    assert TrialPhase.TARGET in phase_events and TrialPhase.DONE in phase_events
    # The durable log holds exactly the trial's records, finished with a trailer.
    log = find_log(tmp_path / "trials", 7)
    assert log is not None
    trial = wait_for(lambda: (t := read_trial(log)).finished and t, 5.0, "the log trailer")
    assert trial.trailer["outcome"] == "done"
    assert trial.records.tobytes() == mine.tobytes()
    assert trial.metadata["condition"]["name"] == "C3"
    assert any(e["kind"] == "phase" for e in trial.events)
    assert status["os"]["gc"] and "loop" in status and status["rate_hz"] == 500.0


def test_command_channel_rejects_bad_commands_and_strangers(tmp_path: Path) -> None:
    with controller_process(tmp_path), ChannelClient(tmp_path) as client:
        bad = [
            ({"type": "fly"}, "unknown command type"),
            (
                {"type": "arm", "trial_id": "7", "condition": C3, "target_depth_m": 0.005},
                "trial_id must be an integer",
            ),
            (
                {
                    "type": "arm",
                    "trial_id": 7,
                    "condition": {**C3, "m": -1},
                    "target_depth_m": 0.005,
                },
                "m must be > 0",
            ),
            (
                {"type": "arm", "trial_id": 7, "condition": C3, "target_depth_m": 0.5},
                "target_depth_m must be",
            ),
            (
                {
                    "type": "arm",
                    "trial_id": 7,
                    "condition": C3,
                    "target_depth_m": 0.005,
                    "speed": 3,
                },
                "unknown field 'speed'",
            ),
            ({"type": "load_model", "path": str(tmp_path / "none.phm")}, "none.phm"),
        ]
        for i, (msg, why) in enumerate(bad):
            reply = client.send_raw(json.dumps({"id": 100 + i, **msg}).encode() + b"\n")
            assert reply["ok"] is False and why in reply["error"], (msg, reply)
        assert client.send_raw(b"{not json\n")["error"] == "malformed JSON"
        # Nothing above reached the loop: no trial is running.
        assert client.request("status")["trial_id"] == 0
        client.request("arm", trial_id=1, condition=C3, target_depth_m=0.005)
        with pytest.raises(ChannelError, match="trial 1 is running"):
            client.request("arm", trial_id=2, condition=C3, target_depth_m=0.005)
        with pytest.raises(ChannelError, match="cannot tare during a trial"):
            client.request("tare")
        client.request("abort", reason="test")
        # A client without the key is turned away.
        key_file = tmp_path / "controller.key"
        good = key_file.read_text()
        key_file.write_text("00" * 32)
        with pytest.raises(ChannelError, match="refused the channel key"):
            ChannelClient(tmp_path).connect()
        assert not ping(tmp_path)  # a refused handshake is no answer
        key_file.write_text(good)
        assert key_for(tmp_path).hex() == good
        assert client.answers() and ping(tmp_path)
    assert not ping(tmp_path)  # the controller is gone
    assert not ping(tmp_path / "never")  # nor was one ever there


def test_estop_latches_until_reset(tmp_path: Path) -> None:
    with controller_process(tmp_path), ChannelClient(tmp_path) as client:
        reader = StreamReader(stream_name(tmp_path), start="newest")
        client.request("arm", trial_id=3, condition=C3, target_depth_m=0.005)
        wait_for(lambda: phase_of(client) == "driving", 20.0, "driving")
        client.request("estop", reason="test button")
        status = client.request("status")
        assert status["state"] == "estop" and status["phase"] == "faulted"
        time.sleep(0.3)
        recs = reader.read().records
        after = recs[(recs["safety_flags"] & int(SafetyFlag.ESTOP)) != 0]
        assert after.size > 10 and np.all(after["v_ref_mps"] == 0.0)
        with pytest.raises(ChannelError, match="reset it first"):
            client.request("arm", trial_id=4, condition=C3, target_depth_m=0.005)
        client.request("reset")
        assert client.request("status")["state"] == "running"
        client.request("arm", trial_id=4, condition=C3, target_depth_m=0.005)


def _read_forever(name: str) -> None:
    reader = StreamReader(name, start="newest")
    while True:
        reader.read()
        time.sleep(0.001)


def _client_forever(data_dir: str) -> None:
    client = ChannelClient(data_dir)
    while True:
        client.request("status")
        time.sleep(0.01)


def test_killed_reader_and_killed_server_do_not_stop_the_loop(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")
    with controller_process(tmp_path), ChannelClient(tmp_path) as client:
        reader = ctx.Process(target=_read_forever, args=(stream_name(tmp_path),))
        server = ctx.Process(target=_client_forever, args=(str(tmp_path),))
        reader.start()
        server.start()
        time.sleep(1.0)
        client.request("arm", trial_id=11, condition=C3, target_depth_m=0.005)
        wait_for(lambda: phase_of(client) == "driving", 20.0, "driving")
        assert reader.pid is not None and server.pid is not None
        os.kill(reader.pid, signal.SIGKILL)
        os.kill(server.pid, signal.SIGKILL)  # the "server" dies mid-trial
        reader.join()
        server.join()
        before = client.request("status")["cycle"]
        outcome = wait_for(
            lambda: (p := phase_of(client)) in ("done", "aborted", "faulted") and p, 40.0
        )
        assert outcome == "done"  # the trial carried on and finished
        assert client.request("status")["cycle"] > before
        log = find_log(tmp_path / "trials", 11)
        assert log is not None
        trial = wait_for(lambda: (t := read_trial(log)).finished and t, 5.0)
        assert np.all(np.diff(trial.records["seq"].astype(np.int64)) == 1)
        # A new server connects and arms the next trial.
        with ChannelClient(tmp_path) as again:
            again.request("arm", trial_id=12, condition=C3, target_depth_m=0.005)


@contextlib.contextmanager
def tiny_disk(path: Path, size: str = "192k") -> Iterator[Path]:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tiny tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount tmpfs: {done.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_full_disk_faults_the_trial_and_the_loop_runs_on(tmp_path: Path) -> None:
    with (
        tiny_disk(tmp_path / "disk") as disk,
        controller_process(disk),
        ChannelClient(disk) as client,
    ):
        # 192 KiB holds about 1300 records: the log fills up a few seconds into the trial.
        client.request("arm", trial_id=21, condition=C3, target_depth_m=0.005)
        outcome = wait_for(
            lambda: (p := phase_of(client)) in ("done", "aborted", "faulted") and p, 40.0
        )
        status = client.request("status")
        assert outcome == "faulted"
        assert "No space left on device" in status["trial_log"]["error"]
        cycles = status["cycle"]
        time.sleep(0.3)
        assert client.request("status")["cycle"] > cycles  # the loop keeps running safely
        assert client.request("ping")["cycle"] > cycles


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_udp_peer_killed_mid_trial_faults_the_trial_with_zero_command(tmp_path: Path) -> None:
    port = _free_udp_port()
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "phrilab",
            "sim-robot",
            "--listen",
            f"127.0.0.1:{port}",
            "--rate",
            "500",
            "--participant",
            "fast",
            "--realtime",
            "--watchdog",
            "25",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert peer.stdout is not None
        assert "listening" in peer.stdout.readline()
        with controller_process(tmp_path, "--robot", f"udp://127.0.0.1:{port}"):
            with ChannelClient(tmp_path) as client:
                wait_for(lambda: client.request("status")["robot"]["x_m"] is not None, 10.0)
                reader = StreamReader(stream_name(tmp_path), start="newest")

                def arm() -> bool:  # refused while the peer's start-up watchdog is cleared
                    try:
                        client.request("arm", trial_id=31, condition=C3, target_depth_m=0.005)
                        return True
                    except ChannelError as exc:
                        assert "not ready" in str(exc)
                        return False

                wait_for(arm, 10.0, "the arm accepted")
                wait_for(lambda: phase_of(client) in ("driving", "faulted"), 20.0, "driving")
                assert phase_of(client) == "driving", client.request("status")
                peer.kill()  # kill -9: no BYE, state simply stops
                peer.wait()
                status = wait_for(
                    lambda: (s := client.request("status"))["phase"] == "faulted" and s, 5.0
                )
                assert "stopped arriving" in status["robot"]["fault"]
                assert status["safety"]["latched"] & int(SafetyFlag.ROBOT_FAULT)
                time.sleep(0.2)
                recs = reader.read().records
        mine = recs[recs["trial_id"] == 31]
        faulted = np.flatnonzero(mine["phase"] == TrialPhase.FAULTED)
        assert faulted.size
        # From the first faulted cycle on, nothing but a zero command.
        assert np.all(mine["v_ref_mps"][faulted[0] :] == 0.0)
        # The fault came within 3 robot cycles of the last state (2.5 periods of timeout).
        last_state = int(np.max(mine["robot_seq"]))
        first = mine[faulted[0]]
        assert int(first["robot_seq"]) in (0, last_state)
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
        if peer.stdout is not None:
            peer.stdout.close()


@pytest.mark.parametrize("robot", ["sim", "udp"])
def test_bench_loop_json_contract(robot: str, tmp_path: Path) -> None:
    """`phrilab bench loop --json` (the issue's keys) on a short real run: a controller process,
    the UDP peer for `udp`, a stream reader in a third process that saw every record."""
    records = tmp_path / "cycles.npz"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "phrilab",
            "bench",
            "loop",
            "--rate",
            "500",
            "--seconds",
            "3",
            "--robot",
            robot,
            "--json",
            "--records",
            str(records),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    data = json.loads(out.stdout)
    kept = np.load(records)
    assert kept["compute"].size == data["records_read"]  # every cycle the reader saw
    assert np.all(np.diff(kept["seq"]) == 1) and np.all(np.diff(kept["t_s"]) > 0)
    pct = np.percentile(kept["compute"], [50, 99])
    assert pct.tolist() == pytest.approx([data["compute_us"]["p50"], data["compute_us"]["p99"]])
    assert data["rate_hz"] == 500.0 and data["robot"] == robot
    assert 1000 <= data["cycles"] <= 2500  # about 3 s at 500 Hz
    for key in ("compute_us", "lateness_us"):
        stats = data[key]
        assert 0 <= stats["p50"] <= stats["p99"] <= stats["max"]
    assert 0.0 <= data["missed_fraction"] <= 1.0
    assert data["lost"] == 0 and data["torn"] == 0 and data["records_read"] >= 1000
    assert data["trials"] >= 1 and "gc" in data["os"]
    assert data["warm"] is True  # the controller's default (--no-warm to compare)


def test_a_burst_of_sigterms_stops_the_controller(tmp_path: Path) -> None:
    """The server's death signal, the supervisor and an operator may all send SIGTERM at
    once. The handler takes no lock (a second SIGTERM inside the first handler's
    `Event.set` once deadlocked the process, its loop stopped for good); every burst ends in
    a clean exit."""
    for attempt in range(3):
        with controller_process(tmp_path / f"d{attempt}") as proc:
            for _ in range(200):
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                raise AssertionError("the controller did not stop after SIGTERM") from None
            assert proc.returncode == 0
