"""The real-time loop runs the control chain on Python scalars (controller.xp.SCALAR); the
simulation runs it on arrays. The same code must give the same numbers, cycle for cycle, in a
closed loop with the simulated plant."""

from __future__ import annotations

import numpy as np
import pytest

from controller.conditions import library
from controller.drivers.sim import SimRobot, SimRobotConfig
from controller.loop import ControlLoop, LoopConfig
from controller.sources import Observation, OracleSource, RulesSource, SubtaskSource
from controller.wire import PHASE, SafetyFlag


def _observe(st: object, scalar: bool) -> Observation:
    vals = (st.t_s, st.x_m, st.v_mps, st.f_int_n, st.f_h_n)  # type: ignore[attr-defined]
    truth = st.truth  # type: ignore[attr-defined]
    if scalar:
        return Observation(*(float(v) for v in vals), truth=int(truth))
    return Observation(
        *(np.array([v], dtype=float) for v in vals), truth=np.array([truth], dtype=np.int8)
    )


def _run(
    condition: str,
    scalar: bool,
    source: SubtaskSource,
    cycles: int = 8000,
    surface: float = float("nan"),
    mischief: bool = False,
    between: bool = False,
) -> list[tuple[float, ...]]:
    robot = SimRobot(SimRobotConfig(participant="fast", material="cardboard", rpm=4500))
    robot.connect()
    loop = ControlLoop(LoopConfig(), [library()[condition]], source, scalar=scalar)
    st = robot.read_state()
    loop.start_trials(np.array([0]), np.array([st.x_m]), np.array([surface]))
    robot.show(int(np.asarray(loop.phase).flat[0]))
    out = []
    for n in range(cycles):
        st = robot.read_state()
        obs = _observe(st, scalar)
        if mischief and n == 2500:  # a corrupt sample: safe stop, latched
            obs.f_int_n = float("nan") if scalar else np.array([np.nan])
        v = loop.step(obs)
        one = [
            float(np.asarray(a).flat[0])
            for a in (v, loop.v_adm, loop.m, loop.b, loop.alpha, loop.depth, loop.safety.energy_j)
        ]
        one += [int(np.asarray(a).flat[0]) for a in (loop.label, loop.raw, loop.phase, loop.flags)]
        out.append(tuple(one))
        robot.show(one[9])
        robot.send_command(one[0])
        if between:  # as the controller process runs it: the plant moves after the cycle
            robot.between_cycles()
        if one[9] >= PHASE.DONE:
            break
    return out


@pytest.mark.parametrize("condition", ["C1", "C2", "C3"])
def test_scalar_and_vector_loops_agree_cycle_for_cycle(condition: str) -> None:
    vector = _run(condition, False, OracleSource(1))
    scalar = _run(condition, True, OracleSource(1))
    assert len(vector) > 1000
    assert scalar == vector  # bit for bit, through a whole trial
    assert vector[-1][9] == PHASE.DONE


def test_plant_moving_between_cycles_is_the_same_trial() -> None:
    """SimRobot.between_cycles moves the plant out of the cycle's deadline; read_state then
    only reports. The trial is the same, sample for sample."""
    inline = _run("C3", True, OracleSource(1))
    between = _run("C3", True, OracleSource(1), between=True)
    assert len(inline) > 1000 and between == inline


def test_distance_schedule_with_rules_source_agrees() -> None:
    vector = _run("T2", False, RulesSource(1, 500.0), surface=0.20)
    scalar = _run("T2", True, RulesSource(1, 500.0), surface=0.20)
    assert scalar == vector
    assert min(r[4] for r in vector) < 0.9  # alpha followed the drill's progress


def test_safe_stop_agrees() -> None:
    vector = _run("C3", False, OracleSource(1), cycles=2600, mischief=True)
    scalar = _run("C3", True, OracleSource(1), cycles=2600, mischief=True)
    assert scalar == vector
    last = vector[-1]
    assert last[0] == 0.0 and last[10] & int(SafetyFlag.NONFINITE)
