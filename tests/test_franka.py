"""The Franka driver (`franka://HOST`): its URL, its rate limiter, and, against the franka-sim
test robot started here on a loopback address of its own (marker `franka`), a real libfranka
session: connect and read, a tracked velocity profile, a jump the robot refuses (a named fault,
then recovery on reset), a closed-loop admittance trial driven by scripted forces from two Net
F/T emulators and compared with the admittance's analytic step response, and the robot killed
mid-trial (a fault within a stated time, reconnection after reset).

The test robot's clock: franka-sim counts robot time in states sent, and on a loaded machine
sends fewer than 1000 a second while its physics follows the wall clock (docs/robots.md), so
the tests compare velocities (measured J(q) dq against the command), never positions against
an integral over robot time."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import controller_process, wait_for

from benchmarks.franka_sim import FrankaSim
from controller.channel import ChannelClient
from controller.conditions import library
from controller.drivers.base import DriverError
from controller.drivers.franka import (
    FAULT_NONE,
    FAULT_REFLEX,
    FrankaConfig,
    FrankaRobot,
    RateLimiter,
    parse_franka_url,
)
from controller.drivers.netft_emulator import NetFTEmulator
from controller.errors import InputError
from controller.process import ControllerConfig
from controller.stream import StreamReader, stream_name

# ------------------------------------------------------------------------- URL and limits


@pytest.mark.parametrize(
    ("url", "axis", "frame", "forces", "timeout_s"),
    [
        ("franka://172.16.0.2", (0.0, 0.0, 1.0), "tool", "sensors", 0.02),
        ("franka://robot.lab?axis=-x&frame=base", (-1.0, 0.0, 0.0), "base", "sensors", 0.02),
        (
            "franka://10.0.0.2?axis=y&forces=estimate&timeout_ms=50",
            (0.0, 1.0, 0.0),
            "tool",
            "estimate",
            0.05,
        ),
    ],
)
def test_franka_urls(
    url: str, axis: tuple[float, ...], frame: str, forces: str, timeout_s: float
) -> None:
    cfg = parse_franka_url(url)
    assert (cfg.axis, cfg.frame, cfg.forces, cfg.state_timeout_s) == (
        axis,
        frame,
        forces,
        timeout_s,
    )


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("udp://1.2.3.4:5", "expected franka://HOST"),
        ("franka://", "expected franka://HOST"),
        ("franka://1.2.3.4:1337", "no port"),
        ("franka://300.1.1.1", "not a valid IPv4"),
        ("franka://bad_host", "not a valid host name"),
        ("franka://1.2.3.4?axis=w", "axis 'w'"),
        ("franka://1.2.3.4?frame=world", "frame must be"),
        ("franka://1.2.3.4?forces=guess", "forces must be"),
        ("franka://1.2.3.4?timeout_ms=-1", "state_timeout_s must be > 0"),
        ("franka://1.2.3.4?timeout_ms=x", "timeout_ms 'x'"),
        ("franka://1.2.3.4?speed=1", "unknown option 'speed'"),
        ("franka://1.2.3.4?axis=x&axis=y", "axis given twice"),
    ],
)
def test_bad_franka_urls_name_the_problem(url: str, words: str) -> None:
    with pytest.raises(InputError, match=words):
        parse_franka_url(url)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"axis": (0.0, 0.0, 2.0)}, "unit 3-vector"),
        ({"max_jerk_mps3": 0.0}, "max_jerk_mps3 must be > 0"),
        ({"answer_window_s": 0.002}, "answer_window_s"),
        ({"watchdog_cycles": 0}, "watchdog_cycles"),
        ({"collision_wrench": (1.0,)}, "collision thresholds"),
    ],
)
def test_bad_franka_configs_name_the_field(change: dict[str, Any], words: str) -> None:
    with pytest.raises(InputError, match=words):
        FrankaConfig(host="127.0.0.1", **change)


def test_the_controller_wants_1khz_and_real_forces_for_a_franka(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="rate_hz: the Franka robot runs at 1000 Hz"):
        ControllerConfig(tmp_path, robot="franka://127.0.0.1", sensors="netft://a,b").validate()
    with pytest.raises(InputError, match="sensors: a Franka robot needs --sensors netft"):
        ControllerConfig(tmp_path, robot="franka://127.0.0.1", rate_hz=1000.0).validate()
    ControllerConfig(
        tmp_path, robot="franka://127.0.0.1?forces=estimate", rate_hz=1000.0
    ).validate()


def test_settings_accept_a_franka_robot() -> None:
    from server.settings import get_settings

    franka = {"rate_hz": 1000, "sensors": "netft://10.0.0.11,10.0.0.12"}
    url = "franka://172.16.0.2?axis=-z"
    assert get_settings(robot=url, **franka).robot == url
    assert get_settings(robot="franka://172.16.0.2", **franka).robot_endpoint is None
    with pytest.raises(InputError, match="robot"):
        get_settings(robot="franka://172.16.0.2?axis=q", **franka)
    # What the controller would refuse, the station refuses before starting it.
    with pytest.raises(InputError, match="rate_hz: the Franka robot runs at 1000 Hz"):
        get_settings(robot="franka://172.16.0.2", sensors=franka["sensors"])


LIMITS = (0.5, 5.0, 2000.0)  # the driver's defaults: m/s, m/s^2, m/s^3


def _run_limiter(targets: np.ndarray) -> np.ndarray:
    lim = RateLimiter(*LIMITS)
    return np.array([lim.step(float(t)) for t in targets])


@pytest.mark.parametrize(
    "targets",
    [
        np.r_[np.zeros(5), np.full(400, 0.3)],  # a step up
        np.r_[np.full(400, 0.3), np.zeros(400)],  # a step to rest (an e-stop)
        np.r_[np.full(300, 0.2), np.full(300, -0.2), np.zeros(300)],  # reversals
        np.r_[np.full(200, 2.0), np.zeros(300)],  # beyond the speed limit
        0.05 * np.sin(np.arange(1000) / 30.0),  # smooth: passes unchanged but for a lag
        np.r_[np.full(50, 1e-4), np.zeros(50), np.full(50, math.nan), np.zeros(50)],  # tiny, NaN
    ],
)
def test_the_rate_limiter_keeps_the_fcis_continuity(targets: np.ndarray) -> None:
    """Backward differences over 1 ms, as the FCI checks them, stay within the bounds; the
    output reaches each held target and overshoots it by at most j_max dt^2."""
    v_max, a_max, j_max = LIMITS
    held = np.r_[np.zeros(1), _run_limiter(np.r_[targets, np.full(300, 0.0)])]
    a = np.diff(held) / 1e-3
    j = np.diff(np.r_[0.0, a]) / 1e-3
    assert np.abs(held).max() <= v_max + j_max * 1e-6
    assert np.abs(a).max() <= a_max + 1e-9
    assert np.abs(j).max() <= j_max * (1 + 1e-9)
    assert held[-1] == 0.0  # comes to rest exactly: the motion can finish
    clean = np.nan_to_num(np.clip(targets, -v_max, v_max))
    final = clean[-1]
    out = _run_limiter(np.r_[targets, np.full(400, final)])
    assert abs(out[-1] - final) < 1e-12
    over = np.max(np.abs(out - np.clip(out, min(clean.min(), 0), max(clean.max(), 0))))
    assert over <= j_max * 1e-6 + 1e-12


def test_preview_is_the_next_step() -> None:
    lim = RateLimiter(*LIMITS)
    for target in (0.1, 0.1, -0.2, 0.0, 0.3):
        assert lim.preview(target) == lim.step(target)


# ------------------------------------------------------------------------- the test robot


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FrankaSim]:
    # Lost commands are counted but do not abort: an unprivileged test process on a shared
    # 2-core machine is descheduled for 20 ms now and then, which the FCI rightly faults.
    with FrankaSim.start(
        log_dir=tmp_path_factory.mktemp("franka-sim"), comm_constraints=False
    ) as s:
        yield s


def _relaunch_if_dead(sim: FrankaSim) -> None:
    if sim.proc is None or sim.proc.poll() is not None:
        sim.launch()


@pytest.fixture
def robot(sim: FrankaSim) -> Iterator[FrankaRobot]:
    _relaunch_if_dead(sim)
    r = FrankaRobot(parse_franka_url(sim.url + "?timeout_ms=500"))
    r.connect()
    try:
        yield r
    finally:
        r.disconnect()


def _cycles(robot: FrankaRobot, commands: np.ndarray) -> np.ndarray:
    """One robot cycle per command: (x, v measured, sent, robot t) per cycle."""
    out = np.zeros((len(commands), 4))
    for k, v in enumerate(commands):
        st = robot.read_state(robot.state_timeout_s)
        out[k] = (st.x_m, st.v_mps, robot.send_command(float(v)), st.t_s)
    return out


@pytest.mark.franka
@pytest.mark.slow
def test_connect_and_read(robot: FrankaRobot) -> None:
    states = [robot.read_state(robot.state_timeout_s) for _ in range(200)]
    for _ in states:
        robot.send_command(0.0)
    seqs = [s.seq for s in states]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))  # the robot's clock, ms
    assert states[-1].t_s > states[0].t_s
    assert all(abs(s.x_m) < 0.002 and abs(s.v_mps) < 0.002 for s in states)  # at rest, at home
    assert all(math.isnan(s.f_int_n) and math.isnan(s.f_h_n) for s in states)  # forces: Net F/T
    assert all(s.fault == FAULT_NONE for s in states)
    # the default axis is the tool's z, which points down at franka-sim's ready pose
    assert np.allclose(robot.axis_base, [0.0, 0.0, -1.0], atol=0.02)
    assert robot.stats.states >= 200 and robot.stats.faults == 0


PEAK_MPS = 0.03
RAMP_S = 1.2


@pytest.mark.franka
@pytest.mark.slow
def test_tracks_a_velocity_profile_along_the_axis(robot: FrankaRobot) -> None:
    """A sin^2 profile out (30 mm/s peak) and back: the measured velocity along the axis (the
    robot model's J(q) dq) follows the command within 1.5 mm/s RMS, 4 mm/s at worst (5 % and
    13 % of the peak), after the best lag of 0-24 cycles (franka-sim's is 6)."""
    n = int(RAMP_S * 1000)
    bump = PEAK_MPS * np.sin(np.pi * np.arange(n) / n) ** 2
    profile = np.r_[bump, -bump, np.zeros(300)]
    rec = _cycles(robot, profile)
    x, v, sent = rec[:, 0], rec[:, 1], rec[:, 2]
    assert np.allclose(sent, profile, atol=2e-4)  # the limiter leaves a smooth profile alone
    errors = {lag: v[lag:] - sent[: len(sent) - lag] for lag in range(25)}
    lag, err = min(errors.items(), key=lambda kv: float(np.sqrt(np.mean(kv[1] ** 2))))
    rms, worst = float(np.sqrt(np.mean(err**2))), float(np.abs(err).max())
    print(f"tracking: lag {lag} cycles, rms {rms * 1e3:.2f} mm/s, max {worst * 1e3:.2f} mm/s")
    assert rms < 1.5e-3 and worst < 4e-3, (lag, rms, worst)
    # out along +X and back: positions move with the command (not compared with an integral
    # over robot time: franka-sim's clock is not its physics' clock)
    assert x[n - 1] > 0.01 and x[2 * n - 1] < x[n - 1] - 0.01
    assert abs(robot.robot_v_cmd_mps - robot.last_sent_mps) < 1e-6  # the robot's echo


@pytest.mark.franka
@pytest.mark.slow
def test_a_jump_the_robot_refuses_is_a_named_fault_cleared_by_reset(sim: FrankaSim) -> None:
    _relaunch_if_dead(sim)
    loose = replace(
        parse_franka_url(sim.url + "?timeout_ms=500"), max_accel_mps2=1e4, max_jerk_mps3=1e9
    )
    robot = FrankaRobot(loose)  # limits far above the FCI's: the jump reaches the robot
    robot.connect()
    try:
        _cycles(robot, np.zeros(20))
        with pytest.raises(DriverError) as fault:
            _cycles(robot, np.full(50, 0.1))
        text = str(fault.value)
        assert "cartesian_motion_generator_" in text and "discontinuity" in text, text
        assert text.startswith("robot fault: ")
        # still on the robot's clock, faulted, commands ignored
        states = [robot.read_state(robot.state_timeout_s) for _ in range(20)]
        assert all(s.fault == FAULT_REFLEX for s in states)
        assert robot.send_command(0.05) == 0.0
        robot.request_reset()

        def healthy() -> bool:
            try:
                return robot.read_state(robot.state_timeout_s).fault == FAULT_NONE
            except DriverError:  # while the robot recovers, the loop runs on its own clock
                return False

        wait_for(healthy, 10, "the recovery")
        assert robot.stats.recoveries == 1
        rec = _cycles(robot, np.r_[np.linspace(0, 0.01, 200), np.full(200, 0.01)])
        assert rec[-1, 1] > 0.008  # moving again, under control
        _cycles(robot, np.r_[np.linspace(0.01, 0, 200), np.zeros(50)])
    finally:
        robot.disconnect()


# --------------------------------------------------------------- through the controller process

C1 = library()["C1"]  # fixed IOAC: m 50 kg, b 400 N s/m
STEP_N = 12.0


class Forces:
    """Two Net F/T emulators whose Fz the test scripts (F_int, F_h in N)."""

    def __init__(self) -> None:
        self.f_int = self.f_h = 0.0
        self.interaction = NetFTEmulator(lambda: (0.0, 0.0, self.f_int, 0.0, 0.0, 0.0))
        self.human = NetFTEmulator(lambda: (0.0, 0.0, self.f_h, 0.0, 0.0, 0.0))

    def __enter__(self) -> Forces:
        self.interaction.start()
        self.human.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.interaction.stop()
        self.human.stop()

    def set(self, f_int: float, f_h: float | None = None) -> None:
        self.f_int, self.f_h = f_int, f_int if f_h is None else f_h

    @property
    def url(self) -> str:
        return f"netft://127.0.0.1:{self.interaction.port},127.0.0.1:{self.human.port}"


def _controller(sim: FrankaSim, forces: Forces, data_dir: Path, timeout_ms: int = 300) -> Any:
    return controller_process(
        data_dir,
        "--robot",
        f"{sim.url}?timeout_ms={timeout_ms}",
        "--sensors",
        forces.url,
        "--rate",
        "1000",
        "--no-realtime",
    )


@contextlib.contextmanager
def _client(data_dir: Path) -> Iterator[ChannelClient]:
    client = ChannelClient(data_dir, timeout_s=10.0)  # the machine may be loaded by others
    try:
        yield client
    finally:
        client.close()


def _arm(client: ChannelClient, trial_id: int) -> None:
    client.request(
        "arm",
        trial_id=trial_id,
        condition=C1.to_dict(),
        target_depth_m=0.005,
        surface_x_m="detect",
        source="rules",
    )


def _records(reader: StreamReader, into: list[np.ndarray]) -> np.ndarray:
    chunk = reader.read()
    if chunk.records.size:
        into.append(chunk.records)
    return np.concatenate(into) if into else np.zeros(0)


@pytest.mark.franka
@pytest.mark.slow
def test_a_closed_loop_admittance_trial_follows_the_admittance_law(
    sim: FrankaSim, tmp_path: Path
) -> None:
    """A 12 N push on both sensors: the robot's measured velocity follows the IOAC's analytic
    step response v(t) = F/b (1 - exp(-b t / m)) (m 50 kg, b 400 N s/m, t on the loop's 1 kHz
    clock) within 2.5 mm/s RMS over 0.8 s (8 % of F/b); releasing the push brings it to rest."""
    _relaunch_if_dead(sim)
    data = tmp_path / "data"
    with Forces() as forces, _controller(sim, forces, data), _client(data) as client:
        wait_for(lambda: client.request("status")["cycle"] > 400, 20, "the loop to run")
        client.request("tare")
        reader = StreamReader(stream_name(data), start="newest")
        got: list[np.ndarray] = []
        _arm(client, 1)
        wait_for(lambda: client.request("status")["phase"] == "armed", 10, "armed")
        _records(reader, got)
        # Each push lasts 900 loop cycles: robot time, whatever the machine's load does to
        # the wall-clock duration.
        for force, cycles in ((STEP_N, 900), (0.0, 600), (-STEP_N, 900), (0.0, 700)):
            start = client.request("status")["cycle"]
            forces.set(force)
            wait_for(lambda c=start + cycles: client.request("status")["cycle"] >= c, 30, "cycles")
            _records(reader, got)  # often enough that the ring never laps the reader
        recs = _records(reader, got)
        client.request("end")
        status = client.request("status")
        assert status["robot"]["fault"] == "", status["robot"]
    np.save(tmp_path / "records.npy", recs)  # for a look after a failure
    pushed = np.flatnonzero(recs["f_int_n"] > STEP_N / 2)
    assert pushed.size > 800, "the push did not reach the loop"
    k0 = int(pushed[0])
    seg = recs[k0 : k0 + 800]
    assert np.all(np.diff(seg["seq"].astype(np.int64)) == 1)  # one record per robot cycle
    f = float(np.median(seg["f_int_n"]))
    assert abs(f - STEP_N) < 0.05
    m, b = 50.0, 400.0
    t = np.arange(seg.size) * 1e-3
    analytic = f / b * (1.0 - np.exp(-b * t / m))
    err = seg["v_mps"] - analytic
    rms = float(np.sqrt(np.mean(err**2)))
    print(
        f"admittance: rms {rms * 1e3:.2f} mm/s, "
        f"final {seg['v_mps'][-1] * 1e3:.2f} of {f / b * 1e3:.2f} mm/s"
    )
    assert rms < 0.08 * f / b, rms
    assert abs(seg["v_mps"][-1] - f / b) < 0.05 * f / b
    assert np.all(seg["phase"] >= 2)  # armed or later: the trial ran
    rest = recs[-50:]
    assert np.abs(rest["v_mps"]).max() < 0.002  # released: at rest again


@pytest.mark.franka
@pytest.mark.slow
def test_the_robot_killed_mid_trial_faults_within_the_timeout_and_reconnects_after_reset(
    sim: FrankaSim, tmp_path: Path
) -> None:
    """SIGKILL of franka-sim while the robot moves: the trial faults with a robot fault within
    the state timeout (300 ms here; the default is 20 ms) plus the loop's reaction; a reset
    before the robot is back leaves the fault; after it is back, a reset reconnects."""
    _relaunch_if_dead(sim)
    data = tmp_path / "data"
    with Forces() as forces, _controller(sim, forces, data), _client(data) as client:
        wait_for(lambda: client.request("status")["cycle"] > 400, 20, "the loop to run")
        client.request("tare")
        _arm(client, 1)
        forces.set(STEP_N)
        wait_for(lambda: client.request("status")["robot"]["v_mps"] > 0.01, 10, "motion")
        t_kill = time.monotonic()
        sim.kill()
        wait_for(lambda: client.request("status")["phase"] == "faulted", 5, "the fault")
        detected_s = time.monotonic() - t_kill
        forces.set(0.0)
        status = client.request("status")
        print(f"killed robot: trial faulted after {detected_s * 1e3:.0f} ms")
        assert detected_s < 0.3 + 0.7, detected_s  # the timeout, plus status polling
        assert status["robot"]["fault"].startswith("robot"), status["robot"]
        assert status["state"] == "faulted"
        with pytest.raises(Exception, match="reset it first"):
            _arm(client, 2)
        client.request("reset")  # nobody there yet: still faulted
        time.sleep(0.5)
        assert client.request("status")["robot"]["fault"]
        sim.launch()
        client.request("reset")
        wait_for(lambda: client.request("status")["robot"]["fault"] == "", 20, "reconnection")
        status = client.request("status")
        assert status["robot"]["link"]["reconnects"] == 1
        assert status["safety"]["latched"] == 0, status["safety"]
        _arm(client, 2)
        running = ("armed", "driving", "contact", "target", "retracted")
        wait_for(lambda: client.request("status")["phase"] in running, 10, "the next trial")
        time.sleep(0.5)
        status = client.request("status")
        assert status["phase"] in running and status["robot"]["fault"] == "", status["robot"]
        client.request("end")
