"""The simulated robot as a robot driver: the plant of controller.sim with one row.

The loop's timer paces it (in real time, or faster with a time scale); the plant moves one
cycle under the last command when the loop reads the next state. The simulated participant
watches the prompt (`show`): a new trial starts when a trial is armed, with the next attempt
drawn from the participant's habits, at a fresh spot of the workpiece.

    driver = SimRobot(SimRobotConfig(material="cardboard", participant=FAST_PARTICIPANT))
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np

from controller.drivers.base import RobotDriver, RobotState
from controller.errors import InputError
from controller.realtime import demote_current_thread
from controller.sim.material import DEFAULT_MATERIAL, load_material
from controller.sim.participant import FAST, Participant, draw_participant, draw_trial
from controller.sim.plant import Plant, PlantConfig, Scene
from controller.wire import PHASE

POPULATION: Final = "population"
"""A participant drawn from the simulated population (with the config's seed)."""
FAST_PARTICIPANT: Final = "fast"
"""The quick test participant (controller.sim.participant.FAST)."""
PARTICIPANTS: Final = (POPULATION, FAST_PARTICIPANT)
"""The simulated participants a station can choose, by name."""


@dataclass(frozen=True)
class SimRobotConfig:
    """The simulated robot's defaults: controller.config.SimSettings takes them from here."""

    rate_hz: float = 500.0
    material: str = DEFAULT_MATERIAL  # a controller.sim material name or file
    rpm: float = 2000.0  # spindle speed, rev/min
    surface_m: float = 0.20  # workpiece surface along X, m
    participant: str = POPULATION  # one of PARTICIPANTS
    seed: int = 1  # the population draw
    plant: PlantConfig | None = None

    def build_participant(self) -> Participant:
        if self.participant == FAST_PARTICIPANT:
            return FAST
        if self.participant == POPULATION:
            return draw_participant(np.random.default_rng([self.seed, 7]), "sim")
        raise InputError(
            f"unknown simulated participant {self.participant!r} ({', '.join(PARTICIPANTS)})"
        )


@dataclass
class SimRobot(RobotDriver):
    """RobotDriver over a one-row Plant."""

    config: SimRobotConfig = field(default_factory=SimRobotConfig)

    @property
    def has_truth(self) -> bool:
        return True

    def __post_init__(self) -> None:
        self.rate_hz = self.config.rate_hz
        self._material = load_material(self.config.material)
        self._person = self.config.build_participant()
        self._rng = np.random.default_rng([self.config.seed, 11])
        self._plant: Plant | None = None
        self._next: Plant | None = None
        self._builder = threading.Thread()
        self._pending: np.ndarray | None = None
        self._state: RobotState | None = None  # measured in between_cycles, not yet read
        self._phase = PHASE.NONE
        self._seq = 0
        self.trials = 0
        self.commands = 0

    def _new_scene(self, x_m: float) -> Plant:
        cfg = self.config
        plant_cfg = replace(cfg.plant or PlantConfig(), rate_hz=cfg.rate_hz)
        scene = Scene(
            participant=self._person,
            intent=draw_trial(self._person, self._rng),
            material=self._material,
            rpm=cfg.rpm,
            surface_m=cfg.surface_m,
            seed=int(self._rng.integers(1 << 62)),
            start_x_m=x_m,
        )
        return Plant([scene], plant_cfg)

    def connect(self) -> None:
        self._plant = self._new_scene(0.0)
        self._prepare_next()

    def _prepare_next(self) -> None:
        """Build the next trial's scene off the loop's thread (a plant takes milliseconds to
        make); arming only swaps it in."""
        self._next = None

        def build() -> None:
            # Off the loop's CPU and priority: at the loop's own FIFO priority and core it
            # would hold the core for the milliseconds a scene takes (FIFO does not share).
            demote_current_thread()
            self._next = self._new_scene(0.0)

        self._builder = threading.Thread(target=build, name="sim-next-scene", daemon=True)
        self._builder.start()

    def disconnect(self) -> None:
        self._plant = None
        self._state = None

    @property
    def plant(self) -> Plant:
        if self._plant is None:
            raise RuntimeError("simulated robot is not connected")
        return self._plant

    def show(self, phase: int) -> None:
        """What the prompt shows; arming a trial starts the participant's next attempt."""
        idle = self._phase == PHASE.NONE or self._phase >= PHASE.DONE
        if idle and PHASE.HOMING <= phase <= PHASE.ARMED:
            self._builder.join()  # normally long done
            nxt = self._next if self._next is not None else self._new_scene(0.0)
            nxt.place(self.plant.x.copy())
            self._plant = nxt
            self.trials += 1
            self._prepare_next()
        self._phase = int(phase)

    def between_cycles(self) -> None:
        """The plant moves one period under the last command and takes its measurements, as
        a real robot does during the period (out of the controller's deadline)."""
        p = self.plant
        if self._pending is not None:
            p.advance(self._pending, np.array([self._phase], dtype=np.int8))
            self._pending = None
        self._state = self._measure(p)

    def read_state(self, timeout_s: float = 0.0) -> RobotState:
        """The state after the last command's period (moved here if `between_cycles` was not
        called since the command)."""
        if self._pending is not None or self._state is None:
            self.between_cycles()
        st, self._state = self._state, None
        assert st is not None
        self._seq += 1
        st.seq = self._seq
        return st

    def _measure(self, p: Plant) -> RobotState:
        m = p.measure()
        return RobotState(
            seq=0,
            t_s=p.t_s,
            x_m=float(m["x_m"][0]),
            v_mps=float(m["v_mps"][0]),
            f_int_n=float(m["f_int_n"][0]),
            f_h_n=float(m["f_h_n"][0]),
            truth=int(m["truth"][0]),
            surface_x_m=float(p.surface_m[0]),
        )

    def send_command(self, v_ref_mps: float) -> float:
        self._pending = np.array([v_ref_mps])
        self.commands += 1
        return v_ref_mps

    def forces_6axis(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """True (noise-free) forces of both sensors as 6-axis readings, drilling axis = Fz."""
        p = self.plant
        return (
            (0.0, 0.0, float(p.f_int[0]), 0.0, 0.0, 0.0),
            (0.0, 0.0, float(p.f_h[0]), 0.0, 0.0, 0.0),
        )
