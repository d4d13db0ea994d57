"""The real-time controller process: one loop per cycle, everything else around it.

    phrilab controller --robot sim --rate 500 --data-dir data
    phrilab controller --robot udp://127.0.0.1:30200 --sensors netft://10.0.0.11,10.0.0.12

Per cycle: read state -> subtask source -> processor -> adaptation -> admittance -> safety ->
command the robot -> publish one record (shared-memory ring; the trial log thread copies it
to the trial's file). The command channel (a thread) validates requests and hands them to
the loop, which applies them between cycles. Only numpy is imported here (no server, no
torch).
"""

from __future__ import annotations

import hashlib
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller import __version__
from controller.admittance import check_rate
from controller.channel import ChannelServer
from controller.conditions import Condition, library
from controller.drivers.base import DriverError, ForceSensor, RobotDriver, RobotState
from controller.errors import InputError, PhrilabError
from controller.loop import ControlLoop, LoopConfig
from controller.realtime import demote_current_thread, release_realtime, request_realtime
from controller.safety import SafetyLimits
from controller.sources import Observation, OracleSource, RulesSource, SubtaskSource
from controller.stream import StreamWriter, stream_name
from controller.timer import CycleTimer
from controller.trial import TrialSettings
from controller.triallog import TrialLog
from controller.wire import (
    EVENT_DTYPE,
    PHASE,
    RECORD_DTYPE,
    Command,
    EventKind,
    SafetyFlag,
    TrialPhase,
    empty_records,
    encode_text,
)

_ROUTINE = int(SafetyFlag.VELOCITY_LIMIT | SafetyFlag.ACCELERATION_LIMIT)  # not events
TARE_WINDOW_S = 0.25
_ROBOT_WATCHDOG = 1  # robot fault code: commands stopped arriving (docs/robot-protocol.md)
STILL_MPS = 0.001


@dataclass(frozen=True)
class ControllerConfig:
    data_dir: Path
    robot: str = "sim"  # sim | udp://HOST:PORT
    sensors: str = "sim"  # sim (forces in the robot's state) | netft://HOST_INT,HOST_H
    rate_hz: float = 500.0
    time_scale: float = 1.0  # sim only: run the simulated robot this much faster
    sim_material: str = "plywood"
    sim_participant: str = "population"
    sim_seed: int = 1
    sim_surface_m: float = 0.20
    sim_rpm: float = 2000.0
    realtime: bool = True  # ask the OS for affinity, FIFO priority, locked memory
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    trial: TrialSettings = field(default_factory=TrialSettings)
    max_cycles: int = 0  # stop after this many cycles (benchmarks); 0 = run until told
    status_period_s: float = 0.1
    warm_cache: bool = True  # the classifier's dry run before each cycle (controller.timer)

    def validate(self) -> None:
        check_rate(self.rate_hz)
        if not (np.isfinite(self.time_scale) and 0.1 <= self.time_scale <= 50):
            raise InputError(f"time scale must be 0.1-50, got {self.time_scale}")
        if self.time_scale != 1.0 and self.robot != "sim":
            raise InputError("--time-scale only applies to the simulated robot")
        if not (self.robot == "sim" or self.robot.startswith("udp://")):
            raise InputError(f"unknown robot {self.robot!r} (sim or udp://HOST:PORT)")
        if not (self.sensors == "sim" or self.sensors.startswith("netft://")):
            raise InputError(f"unknown sensors {self.sensors!r} (sim or netft://HOST,HOST)")


def make_robot(cfg: ControllerConfig) -> RobotDriver:
    if cfg.robot == "sim":
        from controller.drivers.sim import SimRobot, SimRobotConfig

        return SimRobot(
            SimRobotConfig(
                rate_hz=cfg.rate_hz,
                material=cfg.sim_material,
                rpm=cfg.sim_rpm,
                surface_m=cfg.sim_surface_m,
                participant=cfg.sim_participant,
                seed=cfg.sim_seed,
            )
        )
    from controller.drivers.udp import UdpRobot, parse_udp_url

    return UdpRobot(parse_udp_url(cfg.robot, rate_hz=cfg.rate_hz))


def make_sensors(cfg: ControllerConfig) -> tuple[ForceSensor, ForceSensor] | None:
    if cfg.sensors == "sim":
        return None
    from controller.drivers.netft import NetFTSensor, parse_netft_url

    inter, human = parse_netft_url(cfg.sensors)
    return NetFTSensor(inter), NetFTSensor(human)


def _axis(sensor: ForceSensor) -> float:
    """The drilling-axis force of a sensor's newest reading (its configured axis and sign)."""
    reading = sensor.read()
    pick = getattr(sensor, "drilling_force_n", None)
    return float(pick(reading)) if pick is not None else reading.fz_n


class _Request:
    """A validated command waiting for the loop to apply it."""

    __slots__ = ("command", "done", "result", "error")

    def __init__(self, command: Command) -> None:
        self.command = command
        self.done = threading.Event()
        self.result: dict[str, Any] = {}
        self.error: str | None = None


class Controller:
    """The controller process's state; `run()` is the loop."""

    def __init__(self, cfg: ControllerConfig, log: Callable[[str], None] = print) -> None:
        cfg.validate()
        self.cfg = cfg
        self._log = log
        self.data_dir = Path(cfg.data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.rate_hz = cfg.rate_hz
        self.robot = make_robot(cfg)
        self.sensors = make_sensors(cfg)
        self._default = library()["C1"]
        self.loop = ControlLoop(
            LoopConfig(rate_hz=cfg.rate_hz, limits=cfg.limits, trial=cfg.trial),
            [self._default],
            OracleSource(1),
            scalar=True,  # one row on Python scalars: see controller.xp
        )
        self.stream = StreamWriter(stream_name(self.data_dir))
        self.timer = CycleTimer(
            1.0 / cfg.rate_hz,
            time_scale=cfg.time_scale,
            warm=(lambda: self.loop.warm()) if cfg.warm_cache else None,
        )
        self._inbox: deque[_Request] = deque()
        self._stop = threading.Event()
        self._signalled = False  # set by the signal handler (no lock), read by the loop
        self._log_faults: deque[tuple[int, str]] = deque()
        self.trial_log = TrialLog(
            self.stream.name,
            self.data_dir / "trials",
            cfg.rate_hz,
            lambda tid, why: self._log_faults.append((tid, why)),
        )
        self.channel = ChannelServer(self.data_dir, self._handle)
        self.granted: dict[str, Any] = {}
        self._watchdog_resets = 0
        self._watchdog_cycle = 0
        # A robot-paced loop faults when state stops arriving for this long (< 3 cycles).
        self._state_timeout_s = float(getattr(self.robot, "state_timeout_s", 2.5 / cfg.rate_hz))
        self.trial_id = 0
        self.condition: Condition = self._default
        self._condition_snapshot = self._default.to_dict()
        self.source_name = "oracle"
        self.model: dict[str, Any] | None = None
        self._models: dict[str, Any] = {}
        self.cycle = 0
        self.state: RobotState | None = None
        self.robot_fault = ""
        # Software tare: offsets subtracted from both forces; recent raw readings for it.
        self.bias = np.zeros(2)
        self._bias_int = self._bias_h = 0.0
        self._recent = np.zeros((max(2, int(TARE_WINDOW_S * cfg.rate_hz)), 3))
        self._flags_prev = 0
        self._label_prev = -1
        # Preallocated per-cycle buffers.
        self._obs = Observation(t_s=0.0, x_m=0.0, v_mps=0.0, f_int_n=0.0, f_h_n=0.0, truth=-1)
        self._rec = empty_records(1)
        self._fields = {name: self._rec[name] for name in RECORD_DTYPE.names or ()}
        self._ev = np.zeros(1, dtype=EVENT_DTYPE)
        self.events_written = 0
        self.t0_ns = time.perf_counter_ns()

    # --- events --------------------------------------------------------------------------
    def event(
        self, kind: EventKind, code: int = 0, value: float = float("nan"), text: str = ""
    ) -> None:
        ev = self._ev
        ev["seq"] = self.cycle
        ev["t_s"] = self._obs.t_s
        ev["trial_id"] = self.trial_id
        ev["value"] = value
        ev["kind"] = int(kind)
        ev["code"] = code
        ev["text"] = encode_text(text)
        self.stream.write_event(ev)
        self.events_written += 1

    # --- command channel (runs in the channel thread) -----------------------------------
    def _handle(self, cmd: Command) -> dict[str, Any]:
        if cmd.type == "ping":
            return {"t_s": float(self._obs.t_s), "cycle": self.cycle, "version": __version__}
        if cmd.type == "status":
            return self.status()
        if cmd.type == "estop":
            # Latched here at once (the loop reads the latch every cycle), whatever else waits
            # for the loop; the loop then ends the trial and records the event.
            self.loop.safety.estop(slice(None), cmd.fields["reason"])
            self.robot.set_estop(True)
        if cmd.type == "load_model" or (cmd.type == "arm" and cmd.fields["source"] == "model"):
            path = cmd.fields.get("path") or cmd.fields.get("model")
            assert isinstance(path, str)
            self._models[path] = self._load_model(path)
            if cmd.type == "load_model":
                return {k: v for k, v in self._models[path].items() if k != "model"}
        if cmd.type == "arm":  # everything that allocates, done here rather than in the loop
            fields = cmd.fields
            cmd = replace(
                cmd,
                fields={
                    **fields,
                    "prepared": self._prepare_source(fields["source"], fields["model"]),
                    "snapshot": fields["condition"].to_dict(),
                },
            )
        req = _Request(cmd)
        self._inbox.append(req)
        if not req.done.wait(timeout=2.0):
            raise PhrilabError("the control loop did not take the command within 2 s")
        if req.error is not None:
            raise InputError(req.error)
        return req.result

    def _load_model(self, path: str) -> dict[str, Any]:
        from controller.mlp import load_model  # numpy only

        model = load_model(path, rate_hz=self.rate_hz)
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        return {"model": model, "path": path, "sha256": digest}

    # --- commands applied by the loop, between cycles -----------------------------------
    def _apply(self, req: _Request) -> None:
        cmd = req.command
        try:
            req.result = getattr(self, "_cmd_" + cmd.type)(**cmd.fields) or {}
            self.event(EventKind.COMMAND, text=cmd.type)
        except PhrilabError as exc:
            req.error = str(exc)
        except Exception as exc:  # a command bug must not stop the loop
            req.error = f"internal error applying {cmd.type}: {exc!r}"
            self.event(EventKind.FAULT, text=req.error)
        finally:
            req.done.set()

    @property
    def phase(self) -> int:
        return int(self.loop.phase)

    def _running(self) -> bool:
        return PHASE.HOMING <= self.phase <= PHASE.RETRACTED

    def _prepare_source(
        self, source: str, model: str | None
    ) -> tuple[SubtaskSource, dict[str, Any] | None]:
        """A fresh subtask source for a trial, and what identifies its model."""
        if source == "oracle":
            return OracleSource(1), None
        if source == "rules":
            return RulesSource(1, self.rate_hz), None
        from controller.mlp import MlpSource

        assert model is not None
        entry = self._models[model]
        return MlpSource(entry["model"], 1), {"path": entry["path"], "sha256": entry["sha256"]}

    def _cmd_arm(
        self,
        trial_id: int,
        condition: Condition,
        target_depth_m: float,
        surface_x_m: float | None,
        source: str,
        model: str | None,
        prepared: tuple[SubtaskSource, dict[str, Any] | None] | None = None,
        snapshot: dict[str, Any] | None = None,
        workpiece_stiffness_npm: float | None = None,
    ) -> dict[str, Any]:
        if self._running():
            raise InputError(f"trial {self.trial_id} is running: end or abort it first")
        latched = int(self.loop.safety.latched)
        if latched:
            raise InputError(f"safety stop latched ({SafetyFlag(latched)!r}): reset it first")
        if self.robot_fault:
            raise InputError(f"the robot is not ready: {self.robot_fault}")
        if self.state is None:
            raise InputError("no robot state yet")
        if self.state.fault:  # a watchdog trip between trials, being cleared: ask again
            raise InputError(f"the robot is not ready: it reports fault {self.state.fault}")
        src, self.model = prepared or self._prepare_source(source, model)
        self.loop.source = src
        self.source_name = source
        self.trial_id = trial_id
        self.condition = condition
        self._condition_snapshot = snapshot or condition.to_dict()
        surface = np.array([np.nan if surface_x_m is None else surface_x_m])
        self.trial_log.begin(
            trial_id,
            {
                "kind": "recorded",
                "condition": self._condition_snapshot,
                "target_depth_m": target_depth_m,
                "surface_x_m": surface_x_m,
                "workpiece_stiffness_npm": workpiece_stiffness_npm,
                "source": source,
                "model": self.model,
                "robot": self.cfg.robot,
                "sensors": self.cfg.sensors,
                "software_version": __version__,
                "bias_n": self.bias.tolist(),
            },
        )
        self.loop.start_trials(
            np.array([0]),
            np.array([self.state.x_m]),
            surface,
            np.array([target_depth_m]),
            [condition],
            stiffness_npm=np.array(
                [np.nan if workpiece_stiffness_npm is None else workpiece_stiffness_npm]
            ),
        )
        self.robot.show(self.phase)  # a simulated participant starts its attempt this cycle
        self.event(EventKind.PHASE, self.phase, text="armed")
        return {"trial_id": trial_id}

    def _finish_trial(self, phase: TrialPhase, reason: str) -> None:
        if self._running():
            self.loop.lifecycle.finish(slice(None), phase, reason)
            self.event(EventKind.PHASE, int(phase), text=reason)

    def _cmd_abort(self, reason: str) -> dict[str, Any]:
        if not self._running():
            raise InputError("no trial is running")
        self._finish_trial(TrialPhase.ABORTED, reason)
        return {"trial_id": self.trial_id}

    def _cmd_end(self) -> dict[str, Any]:
        if not self._running():
            raise InputError("no trial is running")
        self._finish_trial(TrialPhase.DONE, "ended by the operator")
        return {"trial_id": self.trial_id}

    def _cmd_estop(self, reason: str) -> dict[str, Any]:
        self.loop.safety.estop(slice(None), reason)
        self.robot.set_estop(True)
        self._finish_trial(TrialPhase.FAULTED, f"e-stop: {reason}")
        self.event(EventKind.SAFETY, int(SafetyFlag.ESTOP), text=f"e-stop: {reason}")
        return {}

    def _cmd_reset(self) -> dict[str, Any]:
        if "stopped arriving" in self.robot_fault:
            raise InputError(f"no robot state ({self.robot_fault}); reconnect the robot first")
        self.loop.safety.reset()
        self.robot.set_estop(False)
        self.robot.request_reset()
        self.event(EventKind.SAFETY, 0, text="reset")
        return {}

    def _cmd_tare(self) -> dict[str, Any]:
        if self._running():
            raise InputError("cannot tare during a trial")
        recent = self._recent
        if np.abs(recent[:, 0]).max() > STILL_MPS:
            raise InputError("cannot tare while the robot moves")
        if self.cycle < len(recent):
            raise InputError("not enough readings yet to tare")
        self.bias = self.bias + recent[:, 1:].mean(axis=0)
        self._bias_int, self._bias_h = float(self.bias[0]), float(self.bias[1])
        return {"bias_n": self.bias.tolist()}

    def _cmd_shutdown(self) -> dict[str, Any]:
        self._stop.set()
        return {}

    # --- status (channel and status threads) --------------------------------------------
    def status(self) -> dict[str, Any]:
        st = self.state
        latched = int(self.loop.safety.latched)
        stats = self.timer.stats().to_dict()
        link: Any = getattr(self.robot, "stats", None)
        if link is not None and hasattr(link, "as_dict"):
            link = link.as_dict()
        return {
            "state": "faulted" if self.robot_fault else ("estop" if latched else "running"),
            "version": __version__,
            "rate_hz": self.rate_hz,
            "cycle": self.cycle,
            "t_s": float(self._obs.t_s),
            "phase": TrialPhase(self.phase).name.lower(),
            "trial_id": self.trial_id,
            "condition": self.condition.name,
            "condition_snapshot": self._condition_snapshot,
            "source": self.source_name,
            "model": self.model,
            "label": int(self.loop.label),
            "depth_m": float(self.loop.depth),
            "target_depth_m": float(self.loop.lifecycle.target_m),
            "safety": {
                "latched": latched,
                "flags": [f.name for f in SafetyFlag if f and latched & f] if latched else [],
                "reason": self.loop.safety.reasons[0],
            },
            "robot": {
                "driver": self.cfg.robot,
                "fault": self.robot_fault,
                "x_m": st.x_m if st else None,
                "v_mps": st.v_mps if st else None,
                "f_int_n": float(self._obs.f_int_n),
                "f_h_n": float(self._obs.f_h_n),
                "link": link if isinstance(link, dict) else None,
            },
            "sensors": {"driver": self.cfg.sensors, "bias_n": self.bias.tolist()},
            "loop": stats,
            "os": self.granted,
            "channel": {"connected": self.channel.connected},
            "trial_log": {
                "files": self.trial_log.files_written,
                "error": self.trial_log.last_error,
            },
        }

    def _status_thread(self) -> None:
        demote_current_thread()
        while not self._stop.wait(self.cfg.status_period_s):
            try:
                self.stream.set_status(self.status())
            except (ValueError, TypeError) as exc:
                self._log(f"status: {exc}")

    # --- the loop ------------------------------------------------------------------------
    def _read(self) -> RobotState | None:
        """This cycle's robot state (robot-paced: blocks until the packet), or None."""
        try:
            if self.robot.paces_loop:
                self.timer.prepare()
                # The timeout runs from the last packet's arrival, not from now (a warming
                # sleep must not push the fault past 3 periods), but leaves the robot half a
                # period after a stall of this process (on a VM, the host can take the CPU).
                wait = self._state_timeout_s
                if self.timer.cycles:
                    wait = max(0.5 / self.rate_hz, wait - self.timer.since_start_s())
                st = self.robot.read_state(timeout_s=wait)
                self.timer.mark()
            else:
                self.timer.wait()
                st = self.robot.read_state(timeout_s=0.0)
        except DriverError as exc:
            if self.robot.paces_loop:
                self.timer.wait()  # no packets: keep cycling on our own clock
            self._robot_lost(str(exc) or type(exc).__name__)
            return None
        if st.fault == _ROBOT_WATCHDOG and not self._running() and not self.loop.safety.latched:
            # Between trials the robot holds still: a watchdog trip (a slow start, a hiccup)
            # is cleared at once; during a trial it is a fault like any other.
            if self._watchdog_resets == 0 or self.cycle - self._watchdog_cycle > self.rate_hz:
                self.robot.request_reset()
                self._watchdog_resets += 1
                self._watchdog_cycle = self.cycle
                self.event(EventKind.INFO, st.fault, text="robot watchdog cleared between trials")
        elif st.fault and not self.robot_fault:
            self._robot_lost(f"robot reported fault {st.fault}")
        elif not st.fault and self.robot_fault and not self.robot_fault.startswith("force"):
            self.robot_fault = ""  # the link is back or the robot cleared its fault
        return st

    def _between_cycles(self) -> None:
        try:
            self.robot.between_cycles()
        except DriverError as exc:
            self._robot_lost(str(exc) or type(exc).__name__)

    def _robot_lost(self, why: str) -> None:
        if not self.robot_fault:
            self.robot_fault = (
                why
                if why.startswith(("robot", "force"))
                else f"robot state stopped arriving: {why}"
            )
            # During a trial this is a latched safety stop; between trials the robot already
            # holds still, so it is reported and clears when the robot is back.
            if self._running():
                self.loop.safety.fault(slice(None), SafetyFlag.ROBOT_FAULT, self.robot_fault)
                self._finish_trial(TrialPhase.FAULTED, self.robot_fault)
            self.event(EventKind.FAULT, int(SafetyFlag.ROBOT_FAULT), text=self.robot_fault)

    def _forces(self, st: RobotState) -> tuple[float, float]:
        if self.sensors is None:
            return st.f_int_n, st.f_h_n
        try:
            return (_axis(self.sensors[0]), _axis(self.sensors[1]))
        except DriverError as exc:
            self._robot_lost(f"force sensor: {exc}")
            return float("nan"), float("nan")

    def cycle_once(self) -> None:
        while self._inbox:
            self._apply(self._inbox.popleft())
        while self._log_faults:
            tid, why = self._log_faults.popleft()
            if tid == self.trial_id and self._running():
                self.loop.safety.flags |= int(SafetyFlag.LOG_FAULT)
                self._finish_trial(TrialPhase.FAULTED, why)
            self.event(EventKind.FAULT, int(SafetyFlag.LOG_FAULT), text=why)
        st = self._read()
        self.timer.computing()
        obs = self._obs
        obs.t_s = (time.perf_counter_ns() - self.t0_ns) / 1e9 * self.cfg.time_scale
        if st is not None:
            self.state = st
            f_int, f_h = self._forces(st)
            self._recent[self.cycle % len(self._recent)] = (st.v_mps, f_int, f_h)
            obs.x_m = st.x_m
            obs.v_mps = st.v_mps
            obs.f_int_n = f_int - self._bias_int
            obs.f_h_n = f_h - self._bias_h
            obs.truth = st.truth
        loop = self.loop
        v_ref = loop.step(obs)
        cmd = float(v_ref) if st is not None else 0.0
        if st is not None:
            self.robot.show(int(loop.phase))
            try:
                self.robot.send_command(cmd)
            except DriverError as exc:
                self._robot_lost(str(exc))
        self._publish(st, cmd)
        self.cycle += 1

    def _publish(self, st: RobotState | None, cmd: float) -> None:
        loop, f, obs = self.loop, self._fields, self._obs
        f["seq"][0] = self.cycle
        f["t_s"][0] = obs.t_s
        f["trial_id"][0] = self.trial_id
        f["x_m"][0] = obs.x_m
        f["v_mps"][0] = obs.v_mps
        f["v_adm_mps"][0] = loop.v_adm
        f["v_ref_mps"][0] = cmd
        f["f_int_n"][0] = obs.f_int_n
        f["f_h_n"][0] = obs.f_h_n
        f["m"][0] = loop.m
        f["b_nspm"][0] = loop.b
        f["alpha"][0] = loop.alpha
        depth = loop.depth
        f["depth_m"][0] = depth
        f["energy_j"][0] = loop.safety.energy_j
        probs = loop.probs[0]
        f["p_idle"][0] = probs[0]
        f["p_driving"][0] = probs[1]
        f["p_contact"][0] = probs[2]
        flags = int(loop.flags)
        f["safety_flags"][0] = flags
        f["robot_seq"][0] = st.seq if st is not None else 0
        f["raw_label"][0] = loop.raw
        label = int(loop.label)
        f["label"][0] = label
        f["truth"][0] = obs.truth
        phase = int(loop.phase)
        f["phase"][0] = phase
        f["lateness_us"][0] = self.timer.lateness_ns / 1e3
        f["compute_us"][0] = (time.perf_counter_ns() - self.timer.compute_start_ns) / 1e3
        self.stream.write(self._rec)
        if loop.changed.size:
            why = loop.lifecycle.reason[0]
            name = TrialPhase(phase).name.lower()
            self.event(EventKind.PHASE, phase, float(depth), f"{name}: {why}" if why else name)
        if label != self._label_prev and self._running():
            self.event(EventKind.LABEL, label)
        self._label_prev = label
        new = flags & ~self._flags_prev & ~_ROUTINE
        if new:
            why = loop.safety.reasons[0] or repr(SafetyFlag(new))
            self.event(EventKind.SAFETY, new, float(obs.f_int_n), why)
        self._flags_prev = flags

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
        self.event(EventKind.INFO, text=f"controller {__version__} at {self.rate_hz:g} Hz")
        try:
            self.cycle_once()  # the first state, before anyone can ask for a trial
            self.timer.done()
            self.channel.start()
            while not (self._signalled or self._stop.is_set()):
                self._between_cycles()
                self.cycle_once()
                self.timer.done()
                if self.cfg.max_cycles and self.cycle >= self.cfg.max_cycles:
                    break
        finally:
            self.safe_stop()
        return 0

    def safe_stop(self) -> None:
        """Robot to a stop first, then everything else down."""
        self.loop.safety.estop(slice(None), "controller shutting down")
        self._finish_trial(TrialPhase.ABORTED, "controller shutting down")
        for _ in range(3):
            try:
                self.cycle_once()
            except PhrilabError:
                break
        release_realtime()
        self._stop.set()
        self.trial_log.stop()
        self.channel.close()
        try:
            self.robot.disconnect()
        finally:
            if self.sensors is not None:
                for s in self.sensors:
                    s.disconnect()
            self.stream.close()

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
