"""Ramps and the adaptation policy (controller/adaptation.py).

Expected values are written out from the paper's schedules (Table 2, Sec. 3.1) and from the
ramp formulas; ramp slopes are checked by finite differences.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.adaptation import PARABOLIC_BLEND, AdaptationPolicy, Ramp, ramp_shape
from controller.conditions import RAMPS, library, parse_condition
from controller.subtask import CONTACT, DRIVING, IDLE

LINEAR, PARABOLIC, MINJERK = (RAMPS.index(r) for r in ("linear", "parabolic", "minimum-jerk"))
RATE = 500.0


@pytest.mark.parametrize("shape", [LINEAR, PARABOLIC, MINJERK])
def test_ramp_shapes_end_points_and_monotone(shape: int) -> None:
    s = np.linspace(0.0, 1.0, 10001)
    y = ramp_shape(s, np.full(s.shape, shape))
    assert y[0] == 0.0 and y[-1] == 1.0
    assert np.all(np.diff(y) >= 0.0)
    if shape == LINEAR:
        assert np.array_equal(y, s)
    else:
        h = 1e-6  # zero slope at both ends: no step in the parameter's rate of change
        ends = ramp_shape(np.array([h, 1.0 - h]), np.full(2, shape))
        assert ends[0] / h < 1e-4 and (1.0 - ends[1]) / h < 1e-4


def test_min_jerk_has_zero_end_accelerations_and_parabolic_blends_are_smooth() -> None:
    h = 1e-4
    s = np.array([0.0, h, 2 * h, 1 - 2 * h, 1 - h, 1.0])
    y = ramp_shape(s, np.full(6, MINJERK))
    acc = [(y[2] - 2 * y[1] + y[0]) / h**2, (y[5] - 2 * y[4] + y[3]) / h**2]
    assert abs(acc[0]) < 1e-2 and abs(acc[1]) < 1e-2
    # parabolic: slope continuous where the blends meet the straight middle
    q = PARABOLIC_BLEND
    for knot in (q, 1 - q):
        left, mid, right = ramp_shape(np.array([knot - h, knot, knot + h]), np.full(3, PARABOLIC))
        assert (mid - left) / h == pytest.approx((right - mid) / h, rel=1e-3)
    # the middle is straight with slope 1 / (1 - q)
    a, b = ramp_shape(np.array([0.4, 0.6]), np.full(2, PARABOLIC))
    assert (b - a) / 0.2 == pytest.approx(1.0 / (1.0 - q), rel=1e-12)


def _ramp(initial: list[float], duration_s: float, shape: int) -> Ramp:
    n = len(initial)
    return Ramp(np.array(initial), np.full(n, duration_s), np.full(n, shape), RATE)


def test_linear_ramp_is_exact_and_reaches_the_target_after_t_w() -> None:
    r = _ramp([300.0], 0.2, LINEAR)  # N = 100 cycles
    values = [r.step(np.array([200.0]))[0] for _ in range(150)]
    for k in range(1, 100):
        assert values[k - 1] == pytest.approx(300.0 - 100.0 * k / 100, rel=1e-15)
    assert values[99] == 200.0 and values[98] != 200.0
    assert all(v == 200.0 for v in values[99:])


@pytest.mark.parametrize("shape", [PARABOLIC, MINJERK])
def test_smooth_ramps_reach_the_target_exactly(shape: int) -> None:
    r = _ramp([1.0], 0.2, shape)
    values = np.array([r.step(np.array([0.85]))[0] for _ in range(120)])
    assert np.all(np.diff(values) <= 0.0)
    assert values[99] == 0.85 and values[98] > 0.85
    assert np.all(values[99:] == 0.85)


def test_zero_duration_is_immediate() -> None:
    r = _ramp([1.0, 2.0], 0.0, LINEAR)
    assert r.step(np.array([5.0, 2.0])).tolist() == [5.0, 2.0]


@pytest.mark.parametrize("shape", [LINEAR, PARABOLIC, MINJERK])
def test_target_change_mid_ramp_restarts_from_the_current_value(shape: int) -> None:
    r = _ramp([300.0], 0.2, shape)
    values = [r.step(np.array([200.0]))[0] for _ in range(40)]
    here = values[-1]
    nxt = r.step(np.array([400.0]))[0]
    # first cycle of the new ramp: one step of the shape from where the value was
    frac = ramp_shape(np.array([0.01]), np.array([shape]))[0]
    assert nxt == pytest.approx(here + (400.0 - here) * frac, rel=1e-14)
    assert abs(nxt - here) <= 2.0  # no jump toward the old start or the new target
    rest = [r.step(np.array([400.0]))[0] for _ in range(99)]
    assert rest[-2] != 400.0 and rest[-1] == 400.0  # t_w counted from the change


def test_rows_ramp_independently_with_their_own_shape() -> None:
    r = Ramp(
        np.array([0.0, 0.0, 0.0]),
        np.array([0.2, 0.1, 0.0]),
        np.array([LINEAR, MINJERK, LINEAR]),
        RATE,
    )
    target = np.array([1.0, 1.0, 1.0])
    first = r.step(target).copy()
    assert first[0] == pytest.approx(0.01) and 0 < first[1] < 0.01 and first[2] == 1.0
    for _ in range(49):  # 50 cycles in all: row 1's t_w
        out = r.step(target)
    assert out[1] == 1.0 and out[0] == pytest.approx(0.5)


# --- policy -----------------------------------------------------------------------------


def _policy(names: list[str]) -> AdaptationPolicy:
    lib = library()
    return AdaptationPolicy([lib[n] for n in names], RATE)


def _hold(policy: AdaptationPolicy, label: list[int], x: list[float], n: int) -> tuple:
    out = None
    for _ in range(n):
        out = policy.step(np.array(label, dtype=np.int8), np.array(x))
    assert out is not None
    return tuple(a.copy() for a in out)


def test_fixed_schedule_is_constant() -> None:
    p = _policy(["C1", "T1"])
    for label in (IDLE, DRIVING, CONTACT, IDLE):
        m, b, a = _hold(p, [label, label], [0.0, 0.0], 7)
        assert m.tolist() == [50.0, 30.0] and b.tolist() == [400.0, 2250.0]
        assert a.tolist() == [1.0, 1.0]


def test_subtask_schedule_follows_the_label_with_a_linear_ramp() -> None:
    p = _policy(["C2", "C3"])
    m, b, a = _hold(p, [IDLE, IDLE], [0, 0], 1)
    assert b.tolist() == [300.0, 300.0] and a.tolist() == [1.0, 1.0]  # b_nom at the start
    m, b, a = _hold(p, [DRIVING, DRIVING], [0, 0], 50)  # half of t_w = 200 ms
    assert b.tolist() == pytest.approx([250.0, 250.0]) and a.tolist() == [1.0, 1.0]
    m, b, a = _hold(p, [DRIVING, DRIVING], [0, 0], 50)
    assert b.tolist() == [200.0, 200.0]  # b_low
    m, b, a = _hold(p, [CONTACT, CONTACT], [0, 0], 20)
    assert b.tolist() == pytest.approx([240.0, 240.0])
    assert a[0] == 1.0 and a[1] == pytest.approx(1.0 - 0.15 * 0.2)  # C3 only: alpha too
    m, b, a = _hold(p, [CONTACT, CONTACT], [0, 0], 80)
    assert b.tolist() == [400.0, 400.0] and a.tolist() == [1.0, 0.85]  # b_high, alpha_low
    assert m.tolist() == [50.0, 50.0]


def test_distance_schedule_interpolates_with_progress_and_clips() -> None:
    p = _policy(["T2", "T3"])
    start, surface = np.array([0.0, 0.1]), np.array([0.2, 0.3])
    p.start_trial(np.array([0, 1]), start, surface)
    cases = [(-0.05, 0.0), (0.0, 0.0), (0.05, 0.25), (0.1, 0.5), (0.2, 1.0), (0.25, 1.0)]
    for dx, frac in cases:
        m, b, a = p.step(np.array([DRIVING, DRIVING], dtype=np.int8), start + dx)
        assert a[0] == pytest.approx(1.0 - 0.15 * frac)  # T2: alpha 1.0 -> 0.85
        assert m[0] == 69.0 and b[0] == 711.0
        assert m[1] == pytest.approx(69.0 - 39.0 * frac)  # T3: m 69 -> 30
        assert b[1] == pytest.approx(711.0 + 1539.0 * frac)  # T3: b 711 -> 2250
        assert a[1] == 1.0
    # followed at once: the label plays no part
    m, b, a = p.step(np.array([IDLE, CONTACT], dtype=np.int8), start + 0.1)
    assert a[0] == pytest.approx(0.925) and b[1] == pytest.approx(1480.5)


def test_distance_schedule_with_unknown_surface_stays_at_the_start_values() -> None:
    p = _policy(["T3"])
    p.start_trial(np.array([0]), np.array([0.0]), np.array([np.nan]))
    m, b, a = p.step(np.array([CONTACT], dtype=np.int8), np.array([0.5]))
    assert (m[0], b[0], a[0]) == (69.0, 711.0, 1.0)
    assert p.progress(np.array([0.5]))[0] == 0.0


def test_mixed_batch_and_start_trial_resets_to_initial_values() -> None:
    p = _policy(["C1", "C3", "T3"])
    p.start_trial(np.arange(3), np.zeros(3), np.full(3, 0.2))
    _hold(p, [CONTACT] * 3, [0.2] * 3, 120)
    m, b, a = _hold(p, [CONTACT] * 3, [0.2] * 3, 1)
    assert b.tolist() == [400.0, 400.0, 2250.0] and a.tolist() == [1.0, 0.85, 1.0]
    p.start_trial(np.array([1]), np.zeros(1), np.full(1, 0.2))
    m, b, a = _hold(p, [CONTACT, IDLE, CONTACT], [0.2] * 3, 1)
    assert b[1] == 300.0 and a[1] == 1.0  # back to Idle values at once, no ramp from Contact


def test_set_condition_switches_a_row() -> None:
    p = _policy(["C1", "C1"])
    custom = parse_condition(
        {
            "name": "X",
            "controller": "foac",
            "schedule": "subtask",
            "m": 40,
            "b": {"idle": 100, "driving": 100, "contact": 500},
            "alpha": {"idle": 1, "driving": 1, "contact": 0.8},
            "t_w_s": 0.1,
            "ramp": "minimum-jerk",
        }
    )
    p.set_condition(1, custom)
    p.start_trial(np.array([1]), np.zeros(1), np.full(1, np.nan))  # its next trial
    m, b, a = _hold(p, [IDLE, IDLE], [0, 0], 1)
    assert m.tolist() == [50.0, 40.0] and b.tolist() == [400.0, 100.0]
    m, b, a = _hold(p, [CONTACT, CONTACT], [0, 0], 25)  # half of t_w = 100 ms
    assert b[0] == 400.0 and b[1] == pytest.approx(300.0)  # min-jerk is symmetric: half way
    assert a[1] == pytest.approx(0.9)
    m, b, a = _hold(p, [CONTACT, CONTACT], [0, 0], 25)
    assert b[1] == 500.0 and a[1] == 0.8
    assert p.conditions[1] is custom
