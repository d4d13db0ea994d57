"""The command channel (controller.channel) on a real socket: each way a request fails
reaches the client as its own exception class, never as a message to match; the server's
ControllerLink sorts them by class."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import msgspec
import pytest

from controller.channel import (
    ChannelClient,
    ChannelKeyRefused,
    ChannelSchemaMismatch,
    ChannelServer,
    ChannelUnavailable,
    CommandBusy,
    CommandError,
    CommandInternal,
    CommandInvalid,
    CommandRefused,
    address_for,
    key_for,
)
from controller.conditions import library
from controller.errors import PhrilabError
from controller.wire import commands as wc
from server.supervisor import ControllerLink, ControllerRefused, ControllerUnavailable


def _handler(cmd: wc.Command) -> msgspec.Struct:
    """A controller's answers, one failure kind per command type."""
    if isinstance(cmd, wc.PingRequest):
        return wc.PingResult(t_s=1.5, cycle=3, version="test")
    if isinstance(cmd, wc.TareRequest):
        raise CommandRefused("cannot tare while the robot moves")
    if isinstance(cmd, wc.ResetRequest):
        raise CommandBusy("the control loop did not take the command within 2 s")
    if isinstance(cmd, wc.EndRequest):
        raise KeyError("a bug")
    if isinstance(cmd, wc.LoadModelRequest):
        raise PhrilabError("the model file is gone")  # a plain refusal from deeper down
    if isinstance(cmd, wc.ArmRequest):
        return wc.TrialResult(trial_id=cmd.trial_id)
    return wc.EmptyResult()


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ChannelServer]:
    srv = ChannelServer(tmp_path, _handler)
    srv.start()
    try:
        yield srv
    finally:
        srv.close()


def test_results_come_back_typed_and_as_dicts(server: ChannelServer, tmp_path: Path) -> None:
    with ChannelClient(tmp_path) as client:
        assert client.request("ping") == {"t_s": 1.5, "cycle": 3, "version": "test"}
        assert client.call(wc.PingRequest(id=0)) == wc.PingResult(1.5, 3, "test")
        arm = wc.decode_command(
            msgspec.json.encode(
                {
                    "id": 0,
                    "type": "arm",
                    "trial_id": 4,
                    "condition": library()["C3"].to_dict(),
                    "target_depth_m": 0.005,
                }
            )
        )
        assert client.call(arm) == wc.TrialResult(trial_id=4)
        assert client.request("estop", reason="x") == {}


@pytest.mark.parametrize(
    ("kind", "fields", "cls", "code", "text"),
    [
        ("tare", {}, CommandRefused, wc.ErrorCode.REFUSED, "cannot tare while the robot moves"),
        ("reset", {}, CommandBusy, wc.ErrorCode.BUSY, "did not take the command"),
        ("end", {}, CommandInternal, wc.ErrorCode.INTERNAL, "internal error: KeyError"),
        ("load_model", {"path": "m"}, CommandRefused, wc.ErrorCode.REFUSED, "file is gone"),
        ("abort", {"reason": 5}, CommandInvalid, wc.ErrorCode.INVALID, "reason must be a str"),
        ("fly", {}, CommandInvalid, wc.ErrorCode.INVALID, "unknown command type 'fly'"),
    ],
)
def test_each_failure_has_its_code_and_class(
    server: ChannelServer,
    tmp_path: Path,
    kind: str,
    fields: dict[str, object],
    cls: type[CommandError],
    code: wc.ErrorCode,
    text: str,
) -> None:
    with ChannelClient(tmp_path) as client:
        with pytest.raises(cls, match=text) as info:
            client.request(kind, **fields)
        assert type(info.value) is cls and info.value.code is code
        raw = client.send_raw(msgspec.json.encode({"id": 41, "type": kind, **fields}) + b"\n")
        assert raw == {"id": 41, "ok": False, "error": str(info.value), "code": code.value}
        assert client.request("ping")["cycle"] == 3  # the channel lives on


def test_transport_failures_are_unavailable(server: ChannelServer, tmp_path: Path) -> None:
    with pytest.raises(ChannelUnavailable, match="not reachable"):
        ChannelClient(tmp_path / "elsewhere").request("ping")
    key_file = tmp_path / "controller.key"
    good = key_file.read_text()
    key_file.write_text("00" * 32)
    with pytest.raises(ChannelKeyRefused, match="refused the channel key"):
        ChannelClient(tmp_path).connect()
    key_file.write_text(good)
    client = ChannelClient(tmp_path)
    client.request("ping")
    server.close()  # the controller goes away under a connected client
    with pytest.raises(ChannelUnavailable):
        client.request("ping")
    assert not client.answers()


def test_an_older_controller_is_refused_by_its_schema(tmp_path: Path) -> None:
    """A controller before channel version 2 sends no "channel" in its challenge."""
    key_for(tmp_path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(address_for(tmp_path))
    listener.listen(1)

    def old_controller() -> None:
        conn, _ = listener.accept()
        conn.sendall(b'{"type": "challenge", "nonce": "00ff", "version": 1}\n')
        conn.recv(100)
        conn.close()

    thread = threading.Thread(target=old_controller, daemon=True)
    thread.start()
    try:
        with pytest.raises(ChannelSchemaMismatch, match=r"channel 1\), this side 1 \(channel 2"):
            ChannelClient(tmp_path, timeout_s=2.0).connect()
    finally:
        thread.join(timeout=2.0)
        listener.close()


def test_the_server_link_sorts_failures_by_class(server: ChannelServer, tmp_path: Path) -> None:
    up = SimpleNamespace(available=True, state=SimpleNamespace(value="running"), last_error=None)
    link = ControllerLink(tmp_path, up, timeout_s=2.0)  # type: ignore[arg-type]
    try:
        assert link.request("ping")["version"] == "test"
        with pytest.raises(ControllerRefused, match="cannot tare while the robot moves"):
            link.request("tare")
        with pytest.raises(ControllerRefused, match="internal error"):
            link.request("end")
        server.close()
        with pytest.raises(ControllerUnavailable, match="controller"):
            link.request("status")  # retried once over a fresh connection, then unavailable
    finally:
        link.reset()
