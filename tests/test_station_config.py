"""The station's configuration reaches the controller: the supervisor hands it over as a file
(DATA/controller.json, 0600) that `phrilab controller --config` reads as it is, and a real
`phrilab serve` with lowered velocity and workspace limits runs a controller whose loop obeys
them (checked in the controller's own trial log)."""

from __future__ import annotations

import argparse
import json
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import start_session

from controller.config import load_config
from controller.sim.plant import RobotModel
from controller.trialfile import read_trial
from controller.triallog import find_log
from controller.wire import SafetyFlag
from phrilab.commands import controller as controller_command
from server.settings import controller_config, get_settings
from server.supervisor import ControllerLaunch

pytestmark = pytest.mark.usefixtures("clean_environment")


def test_the_controller_gets_the_station_config_as_a_file(tmp_path: Path) -> None:
    settings = get_settings(
        data_dir=tmp_path / "data",
        time_scale=4,
        realtime=False,
        sim={"participant": "fast", "seed": 3},
        safety={"v_max_mps": 0.05, "f_max_n": 80, "x_max_m": 0.3},
        trial={"timeout_s": 40},
        loop={"force_deadband_n": 0.4},
    )
    launch = ControllerLaunch(controller_config(settings))
    path = launch.write_config()
    assert path == (tmp_path / "data" / "controller.json").resolve()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_config(path) == launch.config
    assert json.loads(path.read_text())["limits"]["v_max_mps"] == 0.05
    path.chmod(0o644)  # a file left readable by others is replaced, not reused
    launch.write_config()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in path.parent.iterdir()] == ["controller.json"]  # no temporary left
    argv = launch.controller_argv()
    assert argv[1:] == ["-m", "phrilab", "controller", "--config", str(path)]
    # What `phrilab controller` runs with, from that command line: the station's config.
    parser = argparse.ArgumentParser()
    controller_command.configure(parser)
    assert controller_command.build_config(parser.parse_args(argv[4:])) == launch.config


# ---------------------------------------------------------------------------- end to end

V_MAX_MPS = 0.04
X_MAX_M = 0.12  # short of the simulated workpiece (0.20 m): the drill never reaches it


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_stations_limits_reach_the_controllers_loop(
    serve_process: Callable[..., Any],
) -> None:
    server = serve_process(
        env={"PHRILAB_SAFETY__V_MAX_MPS": str(V_MAX_MPS)},  # a variable ...
        extra=["--sim-participant", "fast", "--time-scale", "4", "--no-realtime"]
        + ["--x-max", str(X_MAX_M)],  # ... and a flag
    )
    client = server.client()
    state = client.get("/api/controller").json()
    assert state["config"]["limits"]["v_max_mps"] == V_MAX_MPS
    assert state["config"]["limits"]["x_max_m"] == X_MAX_M
    assert state["config"]["limits"]["f_max_n"] == 150.0  # the controller's default
    config_file = server.data_dir / "controller.json"
    assert stat.S_IMODE(config_file.stat().st_mode) == 0o600
    assert load_config(config_file).limits.v_max_mps == V_MAX_MPS

    trial_id = int(start_session(client, ["C1"])["trials"][0]["id"])
    armed = client.post(f"/api/trials/{trial_id}/arm")
    assert armed.status_code == 200, armed.text
    deadline = time.monotonic() + 60
    while True:  # the participant drives the drill toward the workpiece: to the wall
        live = client.get("/api/controller").json()["live"]
        if live.get("x_m") is not None and live["x_m"] >= X_MAX_M - 0.002:
            break
        assert time.monotonic() < deadline, f"the drill did not reach the workspace end: {live}"
        time.sleep(0.05)
    time.sleep(0.5)  # pushing against it for a while
    aborted = client.post(f"/api/trials/{trial_id}/abort", json={"reason": "limits checked"})
    assert aborted.status_code == 200, aborted.text

    deadline = time.monotonic() + 10
    while (path := find_log(server.data_dir / "trials", trial_id)) is None or not np.any(
        (rec := read_trial(path).records)["phase"] >= 7
    ):
        assert time.monotonic() < deadline, "the controller's trial log did not finish"
        time.sleep(0.1)
    rec = rec[rec["trial_id"] == trial_id]
    flags = rec["safety_flags"]
    # The admittance asked for more; the command sent never exceeded the station's limit.
    assert rec["v_adm_mps"].max() > V_MAX_MPS
    assert np.abs(rec["v_ref_mps"]).max() <= V_MAX_MPS + 1e-12
    assert np.any(flags & int(SafetyFlag.VELOCITY_LIMIT))
    # The workspace end held: no command further out once there, and the drill stayed inside.
    at_wall = rec["x_m"] >= X_MAX_M
    assert np.any(flags & int(SafetyFlag.WORKSPACE))
    assert np.all(rec["v_ref_mps"][at_wall] <= 0.0)
    # Past the end only by the robot's coast once commanded to stop: its velocity loop's
    # delay and time constant (controller.sim.plant.RobotModel) and two cycles, at v_max.
    robot = RobotModel()
    coast_s = robot.delay_s + 1.0 / robot.bandwidth_rad_s + 2 / 500
    assert X_MAX_M <= rec["x_m"].max() <= X_MAX_M + V_MAX_MPS * coast_s
