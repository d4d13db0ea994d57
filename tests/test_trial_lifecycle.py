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


def script(
    life: TrialLifecycle, steps: list[tuple[int, float, int]], force_n: float = 0.0
) -> list[tuple[int, ...]]:
    """Run (label, x, cycles) segments on row 0 with a tool-side contact force (F_h - F_int);
    the phase after every cycle."""
    phases = []
    for label, x, n in steps:
        for _ in range(n):
            xs = np.array([x])
            life.measure(xs, np.zeros(1), np.zeros(1), np.array([force_n]))
            life.step(np.array([label], dtype=np.int8), xs)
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


FAST_FILTER = TrialSettings(
    contact_filter_hz=2000.0, compression_filter_hz=2000.0
)  # the contact force settles in a cycle


def test_the_surface_is_found_by_contact_force_never_by_the_label() -> None:
    """A Contact verdict far from the workpiece sets no surface (issue 14's phantom surface);
    the first tool-side force above the threshold while moving in does."""
    life = TrialLifecycle(1, RATE, FAST_FILTER)
    life.arm(np.array([0]), surface_m=np.array([np.nan]), homed=True)
    script(life, [(DRIVING, 0.05, 5), (CONTACT, 0.15, 600)])  # a false Contact, no force
    assert life.phase[0] == P.CONTACT and np.isnan(life.ref_m[0]) and life.depth_m[0] == 0.0
    script(life, [(CONTACT, 0.2, 1)], force_n=2.0)  # below the contact threshold
    assert np.isnan(life.ref_m[0])
    script(life, [(CONTACT, 0.2, 1)], force_n=10.0)
    assert life.ref_m[0] == 0.2  # unregistered workpiece: no compression compensation
    script(life, [(CONTACT, 0.203, 1)], force_n=10.0)
    assert life.depth_m[0] == pytest.approx(0.003) and life.phase[0] == P.CONTACT
    script(life, [(CONTACT, 0.2051, 1)], force_n=10.0)
    assert life.phase[0] == P.TARGET


def test_pulling_back_against_the_handle_finds_no_surface() -> None:
    life = TrialLifecycle(1, RATE, FAST_FILTER)
    life.arm(np.array([0]), surface_m=np.array([np.nan]), homed=True)
    x, v = np.array([0.1]), np.array([-0.02])
    for _ in range(5):  # moving away from the workpiece with F_h - F_int = 10 N
        life.measure(x, v, np.zeros(1), np.array([10.0]))
    assert np.isnan(life.ref_m[0])


@pytest.mark.parametrize(
    ("stiffness_npm", "force_n", "x_m", "depth_mm"),
    [
        (np.nan, 20.0, 0.206, 6.0),  # unregistered: the tip's depth
        (10000.0, 20.0, 0.206, 4.0),  # 2 mm of elastic compression taken off
        (20000.0, 20.0, 0.206, 5.0),
        (10000.0, 0.0, 0.206, 6.0),  # no force, no compression
        (10000.0, 20.0, 0.201, 0.0),  # pressed in but not yet cut: depth 0, never negative
    ],
)
def test_depth_compensates_the_registered_compression(
    stiffness_npm: float, force_n: float, x_m: float, depth_mm: float
) -> None:
    life = TrialLifecycle(1, RATE, FAST_FILTER)
    life.arm(np.array([0]), np.array([0.2]), homed=True, stiffness_npm=np.array([stiffness_npm]))
    for _ in range(3):
        life.measure(np.array([x_m]), np.zeros(1), np.zeros(1), np.array([force_n]))
    assert life.depth_m[0] * 1e3 == pytest.approx(depth_mm, abs=1e-9)


def test_depth_limit_shows_retract_whatever_the_label() -> None:
    """A classifier that never says Contact: RETRACT at target + margin, from Driving."""
    settings = TrialSettings(
        contact_filter_hz=2000.0, compression_filter_hz=2000.0, depth_margin_m=0.001
    )
    life = TrialLifecycle(1, RATE, settings)
    life.arm(np.array([0]), np.array([0.2]), homed=True)
    phases = script(life, [(DRIVING, 0.1, 5), (DRIVING, 0.2055, 5), (DRIVING, 0.2061, 1)], 15.0)
    assert phases[9] == P.DRIVING  # past the target, but not in Contact: no RETRACT yet
    assert phases[10] == P.TARGET and life.excess_m[0] == pytest.approx(0.0001)


def test_the_limit_allows_for_the_registration_tolerance() -> None:
    """With k_reg registered, the limit assumes the stiffest workpiece the tolerance admits."""
    settings = TrialSettings(
        contact_filter_hz=2000.0, compression_filter_hz=2000.0, stiffness_tolerance=0.25
    )
    life = TrialLifecycle(1, RATE, settings)
    life.arm(np.array([0]), np.array([0.2]), homed=True, stiffness_npm=np.array([10000.0]))
    for _ in range(3):  # depth 5.0 mm after 2 mm of compression; at k 12500 it would be 5.4
        life.measure(np.array([0.207]), np.zeros(1), np.zeros(1), np.array([20.0]))
    assert life.depth_m[0] == pytest.approx(0.005)
    assert life.excess_m[0] == pytest.approx(0.0054 - 0.006)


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
