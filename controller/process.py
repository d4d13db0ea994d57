"""The real-time controller process: its parts put together, and the loop that runs them.

    phrilab controller --robot sim --rate 500 --data-dir data
    phrilab controller --robot udp://127.0.0.1:30200 --sensors netft://10.0.0.11,10.0.0.12
    phrilab controller --config station.json

Per cycle: apply queued commands -> read state -> subtask source -> processor -> adaptation
-> admittance -> safety -> command the robot -> publish one record (shared-memory ring; the
trial log thread copies it to the trial's file). The parts, one module each: the drivers
(controller.drivers.registry), the loop (controller.loop), the commands
(controller.command_handler), the fault state (controller.fault_state), publishing
(controller.publisher), the clock (controller.timer). Only numpy (and msgspec for the wire)
is imported here.
"""

from __future__ import annotations

import math
import signal
import threading
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path

import msgspec

from controller import __version__
from controller.channel import ChannelServer
from controller.command_handler import CommandHandler
from controller.conditions import library
from controller.config import ControllerConfig
from controller.drivers.base import DriverError, RobotState
from controller.drivers.registry import make_robot, make_sensors
from controller.errors import PhrilabError
from controller.fault_state import FaultState
from controller.loop import ControlLoop
from controller.publisher import Publisher
from controller.realtime import demote_current_thread, release_realtime, request_realtime
from controller.sources import Observation, OracleSource
from controller.stream import StreamWriter, stream_name
from controller.tare import Tare
from controller.timer import CycleTimer
from controller.triallog import TrialLog
from controller.wire import EventKind, Fault, SafetyFlag, TrialPhase
from controller.wire.commands import ENCODER
from controller.wire.status import (
    ChannelStatus,
    ControllerStatus,
    RobotStatus,
    SafetyStatus,
    SensorsStatus,
    TrialLogStatus,
)

__all__ = ["Controller", "ControllerConfig", "run_controller"]


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _link(
    stats: Mapping[str, int | float | bool | str] | None,
) -> dict[str, int | float | bool | str] | None:
    return None if stats is None else dict(stats)


class Controller:
    """The controller process: composition of its parts; `run()` is the loop."""

    def __init__(self, cfg: ControllerConfig, log: Callable[[str], None] = print) -> None:
        cfg.validate()
        self.cfg = cfg
        self._log = log
        self.data_dir = Path(cfg.data_dir)
        self.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.rate_hz = cfg.rate_hz
        self.robot = make_robot(cfg)
        self.sensors = make_sensors(cfg)
        for sensor in self.sensors or ():
            sensor.tolerate_age_s(1.5 * self.robot.state_timeout_s)
        default = library()["C1"]
        self.loop = ControlLoop(
            cfg.loop_config(),
            [default],
            OracleSource(1),
            scalar=True,  # one row on Python scalars: see controller.xp
        )
        self.stream = StreamWriter(stream_name(self.data_dir))
        self.timer = CycleTimer(
            1.0 / cfg.rate_hz,
            time_scale=cfg.time_scale,
            warm=(lambda: self.loop.warm()) if cfg.warm_cache else None,
        )
        self.obs = Observation(t_s=0.0, x_m=0.0, v_mps=0.0, f_int_n=0.0, f_h_n=0.0, truth=-1)
        self.publisher = Publisher(self.stream, self.loop, self.timer, self.obs)
        self.faults = FaultState(
            self.loop, self.robot, self.publisher, self.finish_trial, cfg.rate_hz
        )
        self.tare = Tare(cfg.rate_hz)
        self._log_faults: deque[tuple[int, str]] = deque()
        self.trial_log = TrialLog(
            self.stream.name,
            self.data_dir / "trials",
            cfg.rate_hz,
            lambda tid, why: self._log_faults.append((tid, why)),
        )
        self.state: RobotState | None = None
        self.commands = CommandHandler(
            cfg,
            self.loop,
            self.robot,
            self.faults,
            self.publisher,
            self.trial_log,
            self.tare,
            self.finish_trial,
            lambda: self.state,
            self.status,
            default,
        )
        self.channel = ChannelServer(self.data_dir, self.commands.handle)
        self.granted: dict[str, str | int | float | bool] = {}
        self._signalled = False  # set by the signal handler (no lock), read by the loop
        # A robot-paced loop faults when state stops arriving for this long (< 3 cycles).
        self._state_timeout_s = self.robot.state_timeout_s

    @property
    def cycle(self) -> int:
        return self.publisher.cycle

    def finish_trial(self, phase: TrialPhase, reason: str) -> None:
        """End the running trial (if any) in `phase`, and record its phase event."""
        if self.loop.trial_running():
            self.loop.lifecycle.finish(slice(None), phase, reason)
            self.publisher.event(EventKind.PHASE, int(phase), text=reason)

    # --- status (channel and status threads) --------------------------------------------
    def status(self) -> ControllerStatus:
        st, obs, loop = self.state, self.obs, self.loop
        latched = int(loop.safety.latched)
        trial = self.commands.trial
        faults = self.faults
        return ControllerStatus(
            state="faulted" if faults.kind else ("estop" if latched else "running"),
            version=__version__,
            rate_hz=self.rate_hz,
            cycle=self.publisher.cycle,
            t_s=float(obs.t_s),
            phase=TrialPhase(int(loop.phase)).label,
            trial_id=self.publisher.trial_id,
            condition=trial.condition.name,
            condition_snapshot=trial.condition,
            source=trial.source,
            model=trial.model,
            label=int(loop.label),
            depth_m=_finite(float(loop.depth)),
            target_depth_m=float(loop.lifecycle.target_m),
            surface_x_m=_finite(float(loop.lifecycle.ref_m)),
            surface_found=bool(self.publisher.surface_found),
            safety=SafetyStatus(
                latched=latched,
                flags=[str(f.name) for f in SafetyFlag if f and latched & f] if latched else [],
                reason=loop.safety.reasons[0],
            ),
            robot=RobotStatus(
                driver=self.cfg.robot,
                fault=faults.message,
                x_m=st.x_m if st else None,
                v_mps=st.v_mps if st else None,
                f_int_n=_finite(float(obs.f_int_n)),
                f_h_n=_finite(float(obs.f_h_n)),
                link=_link(self.robot.link_stats()),
            ),
            sensors=SensorsStatus(driver=self.cfg.sensors, bias_n=self.tare.bias_n),
            loop=self.timer.stats(),
            os=self.granted,
            channel=ChannelStatus(connected=self.channel.connected),
            trial_log=TrialLogStatus(
                files=self.trial_log.files_written, error=self.trial_log.last_error
            ),
        )

    def _status_thread(self) -> None:
        demote_current_thread()
        while not self.commands.stop.wait(self.cfg.status_period_s):
            try:
                doc = msgspec.json.decode(ENCODER.encode(self.status()))
                self.stream.set_status(doc)
            except (ValueError, TypeError, PhrilabError) as exc:
                self._log(f"status: {exc}")

    # --- the loop ------------------------------------------------------------------------
    def _read(self) -> RobotState | None:
        """This cycle's robot state (robot-paced: blocks until the packet), or None."""
        robot, timer = self.robot, self.timer
        try:
            if robot.paces_loop:
                timer.prepare()
                # The timeout runs from the last packet's arrival, not from now (a warming
                # sleep must not push the fault past 3 periods), but leaves the robot half a
                # period after a stall of this process (on a VM, the host can take the CPU).
                wait = self._state_timeout_s
                if timer.cycles:
                    wait = max(0.5 / self.rate_hz, wait - timer.since_start_s())
                st = robot.read_state(timeout_s=wait)
                timer.mark()
            else:
                timer.wait()
                st = robot.read_state(timeout_s=0.0)
        except DriverError as exc:
            if robot.paces_loop:
                timer.wait()  # no packets: keep cycling on our own clock
            self.faults.latch(Fault.ROBOT_STATE_LOST, str(exc) or type(exc).__name__)
            return None
        self.faults.robot_reports(st.fault)
        return st

    def _between_cycles(self) -> None:
        try:
            self.robot.between_cycles()
        except DriverError as exc:
            self.faults.latch(Fault.ROBOT_STATE_LOST, str(exc) or type(exc).__name__)

    def _forces(self, st: RobotState) -> tuple[float, float]:
        if self.sensors is None:
            return st.f_int_n, st.f_h_n
        inter, human = self.sensors
        try:
            return (
                inter.drilling_force_n(inter.read()),
                human.drilling_force_n(human.read()),
            )
        except DriverError as exc:
            self.faults.latch(Fault.FORCE_SENSOR, str(exc))
            return math.nan, math.nan

    def _drain_sensors(self) -> None:
        """A cycle without robot state still reads the sensors (their streams keep coming):
        else the first reading when the robot is back looks stale and faults the station."""
        for sensor in self.sensors or ():
            try:
                sensor.read()
            except DriverError:
                pass  # reported when a robot state needs the forces

    def cycle_once(self) -> None:
        self.commands.apply_pending()
        while self._log_faults:
            tid, why = self._log_faults.popleft()
            self.faults.trial_log_failed(tid, why, self.publisher.trial_id)
        st = self._read()
        timer = self.timer
        timer.computing()
        obs = self.obs
        obs.t_s = timer.t_s
        if st is None and self.sensors is not None:
            self._drain_sensors()
        if st is not None:
            self.state = st
            f_int, f_h = self._forces(st)
            tare = self.tare
            tare.add(self.publisher.cycle, st.v_mps, f_int, f_h)
            obs.x_m = st.x_m
            obs.v_mps = st.v_mps
            obs.f_int_n = f_int - tare.bias_int_n
            obs.f_h_n = f_h - tare.bias_h_n
            obs.truth = st.truth
        loop = self.loop
        v_ref = loop.step(obs)
        sent = 0.0  # nothing reaches the robot without its state, or when the send fails
        if st is not None:
            self.robot.show(int(loop.phase))
            try:
                sent = self.robot.send_command(float(v_ref))
            except DriverError as exc:
                self.faults.latch(Fault.ROBOT_STATE_LOST, str(exc))
        self.publisher.publish(st.seq if st is not None else 0, sent)

    def run(self) -> int:
        """Run until shutdown (command, signal or max_cycles); returns the exit code."""
        if self.cfg.realtime:  # before the robot connects: its watchdog starts with us
            self.granted = request_realtime()
        self.robot.connect()
        if self.sensors is not None:
            for s in self.sensors:
                s.connect()
        self.trial_log.start()
        status = threading.Thread(target=self._status_thread, name="status", daemon=True)
        status.start()
        self.publisher.event(
            EventKind.INFO, text=f"controller {__version__} at {self.rate_hz:g} Hz"
        )
        stop = self.commands.stop
        try:
            self._drain_sensors()  # vouches for their freshness: connecting took time
            self.cycle_once()  # the first state, before anyone can ask for a trial
            self.timer.done()
            self.channel.start()
            while not (self._signalled or stop.is_set()):
                self._between_cycles()
                self.cycle_once()
                self.timer.done()
                if self.cfg.max_cycles and self.publisher.cycle >= self.cfg.max_cycles:
                    break
        finally:
            self.safe_stop()
        return 0

    def safe_stop(self) -> None:
        """Robot to a stop first, then everything else down. Each step runs whatever the
        steps before it raised (a read-only or full data directory, a sensor gone): the robot,
        the sensors and the stream are always released; the errors are logged, the first one
        re-raised at the end."""
        errors: list[BaseException] = []

        def step(what: str, action: Callable[[], object]) -> None:
            try:
                action()
            except Exception as exc:  # the next step must still run
                errors.append(exc)
                self._log(f"phrilab controller: safe stop, {what}: {exc!r}")

        step("e-stop", lambda: self.loop.safety.estop(slice(None), "controller shutting down"))
        step("trial", lambda: self.finish_trial(TrialPhase.ABORTED, "controller shutting down"))
        for _ in range(3):
            try:
                self.cycle_once()
            except PhrilabError:
                break
            except Exception as exc:
                errors.append(exc)
                self._log(f"phrilab controller: safe stop, last cycles: {exc!r}")
                break
        step("real-time grants", release_realtime)
        self.commands.stop.set()
        step("trial log", self.trial_log.stop)
        step("command channel", self.channel.close)
        step("robot", self.robot.disconnect)
        for sensor in self.sensors or ():
            step("force sensor", sensor.disconnect)
        step("stream", self.stream.close)
        if errors:
            raise errors[0]

    def request_stop(self, *_: object) -> None:
        """SIGTERM / SIGINT handler. It takes no lock: it runs between two bytecodes of the
        main thread, possibly inside `Event.set` with the event's lock held (a second SIGTERM
        during the first handler deadlocked the process that way); the loop reads the flag."""
        self._signalled = True


def run_controller(cfg: ControllerConfig, log: Callable[[str], None] = print) -> int:
    ctl = Controller(cfg, log)
    signal.signal(signal.SIGTERM, ctl.request_stop)
    signal.signal(signal.SIGINT, ctl.request_stop)
    log(
        f"phrilab controller: robot {cfg.robot}, {cfg.rate_hz:g} Hz, data {cfg.data_dir}, "
        f"stream {ctl.stream.name}"
    )
    return ctl.run()
