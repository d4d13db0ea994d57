"""Drivers by URL scheme (controller.drivers.registry), the capabilities every driver has
(controller.drivers.base), and the honest record: a controller running a driver that limits
its commands records what the driver sent, not what the loop asked for."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import wait_for

from controller.channel import ChannelClient
from controller.conditions import library
from controller.config import ControllerConfig, SimSettings
from controller.drivers.base import ForceReading
from controller.drivers.netft import NetFTConfig, NetFTSensor
from controller.drivers.registry import (
    ROBOTS,
    SENSORS,
    DriverKind,
    make_robot,
    make_sensors,
    register_robot,
    robot_kind,
)
from controller.drivers.sim import SimRobot, SimRobotConfig
from controller.drivers.udp import UdpRobot, parse_udp_url
from controller.errors import InputError
from controller.process import Controller
from controller.stream import StreamReader, stream_name
from controller.wire import TrialPhase

LIMIT_MPS = 0.004


class LimitedSim(SimRobot):
    """The simulated robot behind a driver-side speed limit, keeping what it sent."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.sent: list[float] = []

    def send_command(self, v_ref_mps: float) -> float:
        v = super().send_command(min(LIMIT_MPS, max(-LIMIT_MPS, v_ref_mps)))
        self.sent.append(v)
        return v


def _limited(url: str, cfg: ControllerConfig) -> LimitedSim:
    return LimitedSim(SimRobotConfig(rate_hz=cfg.rate_hz, participant=cfg.sim.participant))


def _no_address(url: str) -> None:
    if url != "limited":
        raise InputError(f"{url!r}: write limited")


@pytest.fixture
def limited() -> Iterator[None]:
    register_robot(DriverKind("limited", "limited", _no_address, _limited, simulated=True))
    try:
        yield
    finally:
        del ROBOTS["limited"]


def test_the_registry_picks_drivers_by_scheme(tmp_path: Path) -> None:
    assert set(ROBOTS) >= {"sim", "udp"} and set(SENSORS) >= {"sim", "netft"}
    udp = ControllerConfig(data_dir=tmp_path, robot="udp://127.0.0.1:7600", rate_hz=1000.0)
    robot = make_robot(udp)
    assert isinstance(robot, UdpRobot) and robot.rate_hz == 1000.0
    assert isinstance(make_robot(ControllerConfig(data_dir=tmp_path)), SimRobot)
    assert make_sensors(ControllerConfig(data_dir=tmp_path)) is None
    assert set(ROBOTS) >= {"franka"}
    with pytest.raises(
        InputError, match=r"unknown robot 'kuka://a' \(sim, udp://HOST:PORT, franka://HOST"
    ):
        robot_kind("kuka://a")
    with pytest.raises(InputError, match="takes no address"):
        robot_kind("sim://x")


def test_capabilities_have_defaults_on_the_base() -> None:
    sim = SimRobot(SimRobotConfig(rate_hz=500.0))
    assert sim.state_timeout_s == pytest.approx(2.5 / 500.0) and sim.link_stats() is None
    udp = UdpRobot(parse_udp_url("udp://127.0.0.1:7600"))
    assert udp.link_stats() == udp.stats.as_dict() and udp.link_stats()["received"] == 0
    reading = ForceReading(seq=1, fx_n=1.0, fy_n=2.0, fz_n=3.0, tx_nm=0, ty_nm=0, tz_nm=0)
    netft = NetFTSensor(NetFTConfig(host="127.0.0.1", drill_axis="fx", drill_sign=-1.0))
    assert netft.drilling_force_n(reading) == -1.0


def test_the_record_holds_what_the_driver_sent(tmp_path: Path, limited: None) -> None:
    cfg = ControllerConfig(
        data_dir=tmp_path / "d",
        robot="limited",
        time_scale=20.0,
        realtime=False,
        warm_cache=False,
        max_cycles=5000,
        sim=SimSettings(participant="fast"),
    )
    ctl = Controller(cfg, log=lambda _: None)
    robot = ctl.robot
    assert isinstance(robot, LimitedSim)
    reader = StreamReader(stream_name(cfg.data_dir), start="oldest")
    runner = threading.Thread(target=ctl.run, daemon=True)
    runner.start()
    try:
        with ChannelClient(cfg.data_dir) as client:
            # The loop thread opens the channel when it starts: wait for it (a busy machine
            # can take longer than any fixed number of immediate retries).
            wait_for(client.answers, 30.0, "the controller's channel")
            client.request(
                "arm", trial_id=5, condition=library()["C3"].to_dict(), target_depth_m=0.005
            )
        runner.join(timeout=60.0)
        assert not runner.is_alive()
        records = reader.read().records
    finally:
        reader.close()
    mine = records[records["trial_id"] == 5]
    driving = mine[mine["phase"] >= TrialPhase.DRIVING]
    assert driving.size > 100  # the participant drove
    # The loop asked for more than the driver's limit; the record holds what was sent.
    assert np.abs(mine["v_adm_mps"]).max() > 2 * LIMIT_MPS
    assert np.abs(records["v_ref_mps"]).max() <= LIMIT_MPS
    assert records["v_ref_mps"].tolist() == robot.sent  # one send per published cycle


def test_a_command_refused_busy_is_never_applied_later(tmp_path: Path) -> None:
    """The channel answers BUSY when the loop does not take a command within 2 s; that
    command must then be dropped, not applied when the loop catches up (an arm refused to
    the operator must not start a trial a moment later). The same arm taken in time starts
    the trial (the control)."""
    from controller.wire.commands import ArmRequest, CommandBusy

    cfg = ControllerConfig(
        data_dir=tmp_path / "d",
        realtime=False,
        warm_cache=False,
        sim=SimSettings(participant="fast"),
    )
    ctl = Controller(cfg, log=lambda _: None)
    ctl.robot.connect()
    ctl.trial_log.start()
    try:
        ctl.cycle_once()  # the first robot state: an arm can be applied from here on
        arm = ArmRequest(id=1, trial_id=9, condition=library()["C1"], target_depth_m=0.005)
        with pytest.raises(CommandBusy, match="not applied"):
            ctl.commands.handle(arm)  # nothing runs the loop: it is not taken in 2 s
        ctl.commands.apply_pending()  # the loop catching up
        assert not ctl.loop.trial_running()
        # The control: taken while the channel thread still waits, it starts the trial.
        replies: list[object] = []
        waiter = threading.Thread(target=lambda: replies.append(ctl.commands.handle(arm)))
        waiter.start()
        wait_for(lambda: ctl.commands._inbox, 5.0, "the arm in the loop's inbox")
        ctl.commands.apply_pending()
        waiter.join(5.0)
        assert ctl.loop.trial_running() and len(replies) == 1
    finally:
        ctl.safe_stop()
