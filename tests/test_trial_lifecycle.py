"""Trial lifecycle in the controller (controller/trial.py), from scripted label/position runs."""

from __future__ import annotations

import numpy as np
import pytest

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.trial import TrialLifecycle, TrialSettings
from controller.wire import TrialPhase as P

RATE = 500.0
DT = 1.0 / RATE


def script(life: TrialLifecycle, steps: list[tuple[int, float, int]]) -> list[tuple[int, ...]]:
    """Run (label, x, cycles) segments on row 0; the phase after every cycle."""
    phases = []
    for label, x, n in steps:
        for _ in range(n):
            life.step(np.array([label], dtype=np.int8), np.array([x]))
            phases.append(int(life.phase[0]))
    return phases


def distinct(phases: list[int]) -> list[P]:
    out: list[P] = []
    for p in phases:
        if not out or out[-1] != p:
            out.append(P(p))
    return out


def test_full_trial_with_a_calibrated_surface() -> None:
    settings = TrialSettings(target_depth_m=0.005, retract_margin_m=0.003, rest_s=0.5)
    life = TrialLifecycle(1, RATE, settings)
    assert life.phase[0] == P.NONE
    life.arm(np.array([0]), surface_m=np.array([0.2]))
    assert life.phase[0] == P.HOMING
    phases = script(
        life,
        [
            (IDLE, 0.03, 10),  # still away from home
            (IDLE, 0.001, 5),  # within 2 mm of home: START shown
            (DRIVING, 0.1, 20),
            (CONTACT, 0.199, 5),  # contact detected before the calibrated surface: depth 0
            (CONTACT, 0.203, 5),
            (CONTACT, 0.2051, 5),  # 5.1 mm below the surface
            (CONTACT, 0.199, 5),  # out by 1 mm only
            (DRIVING, 0.196, 250),  # 4 mm out: retracted, then 0.5 s rest
        ],
    )
    assert distinct(phases) == [
        P.HOMING,
        P.ARMED,
        P.DRIVING,
        P.CONTACT,
        P.TARGET,
        P.RETRACTED,
        P.DONE,
    ]
    assert phases[14] == P.ARMED and phases[15] == P.DRIVING
    assert phases.index(P.TARGET) == 15 + 20 + 10  # first cycle at 5.1 mm
    assert life.ref_m[0] == 0.2  # depth from the calibrated surface
    assert life.max_depth_m[0] == pytest.approx(0.0051)
    retracted = phases.index(P.RETRACTED)
    assert retracted == 15 + 20 + 15 + 5
    assert phases.index(P.DONE) - retracted == 250 - 1  # rest_s = 250 cycles incl. the first
    assert life.depth_m[0] == 0.0  # depth reads 0 once retracted


def test_depth_from_the_contact_position_when_the_surface_is_unknown() -> None:
    life = TrialLifecycle(1, RATE)
    life.arm(np.array([0]), surface_m=np.array([np.nan]), homed=True)
    assert life.phase[0] == P.ARMED
    script(life, [(DRIVING, 0.05, 5), (CONTACT, 0.15, 1)])
    assert life.phase[0] == P.CONTACT and life.ref_m[0] == 0.15
    script(life, [(CONTACT, 0.153, 1)])
    assert life.depth_m[0] == pytest.approx(0.003) and life.phase[0] == P.CONTACT
    script(life, [(CONTACT, 0.155, 1)])
    assert life.phase[0] == P.TARGET


def test_contact_straight_from_armed_passes_through_driving() -> None:
    life = TrialLifecycle(1, RATE)
    life.arm(np.array([0]), surface_m=np.array([0.2]), homed=True)
    changed = life.step(np.array([CONTACT], dtype=np.int8), np.array([0.2]))
    assert life.phase[0] == P.CONTACT and changed.tolist() == [0]


def test_step_reports_rows_whose_phase_changed() -> None:
    life = TrialLifecycle(3, RATE)
    life.arm(np.array([0, 1]), surface_m=np.array([0.2, 0.2]), homed=True)
    changed = life.step(np.array([DRIVING, IDLE, DRIVING], dtype=np.int8), np.zeros(3))
    assert changed.tolist() == [0]  # row 1 waits, row 2 has no trial
    assert life.phase.tolist() == [P.DRIVING, P.ARMED, P.NONE]
    assert life.step(np.array([DRIVING] * 3, dtype=np.int8), np.zeros(3)).tolist() == [1]


def test_finish_aborts_running_trials_only() -> None:
    life = TrialLifecycle(3, RATE)
    life.arm(np.array([0, 1]), surface_m=np.full(2, 0.2), homed=True)
    life.phase[1] = P.DONE
    life.finish(slice(None), P.ABORTED, reason="operator abort")
    assert life.phase.tolist() == [P.ABORTED, P.DONE, P.NONE]
    assert life.reason == ["operator abort", "", ""]
    life.arm(np.array([0]), surface_m=np.array([0.2]), homed=True)  # re-arm clears the reason
    assert life.reason[0] == "" and life.phase[0] == P.ARMED
    life.finish(np.array([0]), P.FAULTED, reason="robot fault")
    assert life.phase[0] == P.FAULTED


def test_timeout_aborts() -> None:
    life = TrialLifecycle(2, RATE, TrialSettings(timeout_s=0.101))
    life.arm(np.array([0, 1]), surface_m=np.full(2, 0.2), homed=True)
    life.arm(np.array([1]), surface_m=np.array([0.2]))  # row 1 homes: not timed yet
    phases = script(life, [(DRIVING, 0.1, 51)])
    assert phases[49] == P.DRIVING and phases[50] == P.ABORTED  # 51 cycles = 0.102 s
    assert life.reason[0] == "timeout"
    assert life.elapsed_s[0] == pytest.approx(51 * DT)
    assert life.phase[1] == P.HOMING and life.elapsed_s[1] == 0.0


def test_homing_command_moves_toward_home_speed_limited() -> None:
    life = TrialLifecycle(3, RATE, TrialSettings(home_x_m=0.0, home_speed_mps=0.05))
    life.arm(np.array([0, 1]), surface_m=np.full(2, 0.2))
    v = life.homing_command(np.array([0.1, -0.005, 0.3]))
    assert v.tolist() == pytest.approx([-0.05, 0.02, 0.0])  # P gain 4 /s, row 2 not homing


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"target_depth_m": 0.0}, "target_depth_m"),
        ({"rest_s": float("inf")}, "rest_s"),
        ({"target_depth_m": 0.06}, "beyond 50 mm"),
        ({"timeout_s": -1.0}, "timeout_s"),
    ],
)
def test_settings_are_validated(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(InputError, match=field):
        TrialSettings(**kwargs)
