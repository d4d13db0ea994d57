"""Safety layer (controller/safety.py): one test per behaviour, plus their order."""

from __future__ import annotations

import numpy as np
import pytest

from controller.admittance import FractionalOrderAdmittance, IntegerOrderAdmittance
from controller.errors import InputError
from controller.safety import Safety, SafetyLimits
from controller.wire import SafetyFlag

RATE = 500.0
F = SafetyFlag
FREE = SafetyLimits(a_max_mps2=1e9)  # acceleration limit out of the way


def one(x: float) -> np.ndarray:
    return np.array([x])


def step(
    s: Safety, v_adm: float, x: float = 0.1, v: float = 0.0, f_int: float = 0.0, f_h: float = 0.0
) -> tuple[float, SafetyFlag]:
    out = s.step(one(v_adm), one(x), one(v), one(f_int), one(f_h))
    return float(out[0]), SafetyFlag(int(s.flags[0]))


def test_velocity_limit_clamps_both_ways() -> None:
    s = Safety(1, RATE, FREE)
    assert step(s, 0.2) == (0.2, F.NONE)
    assert step(s, 0.5) == (0.3, F.VELOCITY_LIMIT)
    assert step(s, -0.9) == (-0.3, F.VELOCITY_LIMIT)
    assert step(s, -0.3) == (-0.3, F.NONE)


def test_acceleration_limit_on_v_ref() -> None:
    s = Safety(1, RATE)  # a_max 4 m/s^2: 8 mm/s per cycle at 500 Hz
    dv = 4.0 / RATE
    out = [step(s, 0.05) for _ in range(8)]
    assert [v for v, _ in out[:6]] == pytest.approx([dv * k for k in range(1, 7)])
    assert all(flag == F.ACCELERATION_LIMIT for _, flag in out[:6])
    assert out[6] == (0.05, F.NONE) and out[7] == (0.05, F.NONE)
    v, flag = step(s, -0.05)  # deceleration is limited as well
    assert v == pytest.approx(0.05 - dv) and flag == F.ACCELERATION_LIMIT


def test_force_limit_latches_a_stop() -> None:
    s = Safety(1, RATE, FREE)
    assert step(s, 0.1, f_int=149.0)[0] == 0.1
    v, flag = step(s, 0.1, f_int=151.0)
    assert v == 0.0 and F.FORCE_LIMIT in flag
    v, flag = step(s, 0.1, f_int=0.0)  # the force is gone: still stopped
    assert v == 0.0 and F.FORCE_LIMIT in flag
    assert "150" in s.reasons[0]
    s.reset()
    assert step(s, 0.1) == (0.1, F.NONE)
    v, flag = step(s, 0.1, f_h=-200.0)  # the handle sensor counts too
    assert v == 0.0 and F.FORCE_LIMIT in flag


def test_workspace_blocks_further_out_and_allows_back_in() -> None:
    lim = SafetyLimits(a_max_mps2=1e9, x_min_m=-0.05, x_max_m=0.45)
    s = Safety(1, RATE, lim)
    assert step(s, 0.1, x=0.44) == (0.1, F.NONE)
    assert step(s, 0.1, x=0.45) == (0.0, F.WORKSPACE)  # at the bound, moving out
    assert step(s, 0.1, x=0.5) == (0.0, F.WORKSPACE)
    assert step(s, -0.1, x=0.5) == (-0.1, F.NONE)  # back in is free
    assert step(s, -0.1, x=-0.05) == (0.0, F.WORKSPACE)
    assert step(s, 0.1, x=-0.06) == (0.1, F.NONE)
    assert not s.latched.any()  # blocking is not a stop


def test_estop_zeroes_v_ref_in_the_same_cycle_until_reset() -> None:
    s = Safety(2, RATE)  # with the acceleration limit: the e-stop is not ramped
    for _ in range(100):
        s.step(np.array([0.2, 0.2]), np.full(2, 0.1), np.zeros(2), np.zeros(2), np.zeros(2))
    assert s.v_ref.tolist() == [0.2, 0.2]
    s.estop(np.array([0]), reason="operator button")
    out = s.step(np.array([0.2, 0.2]), np.full(2, 0.1), np.zeros(2), np.zeros(2), np.zeros(2))
    assert out.tolist() == [0.0, 0.2]
    assert F.ESTOP in SafetyFlag(int(s.flags[0])) and s.flags[1] == 0
    assert s.reasons[0] == "operator button"
    for _ in range(500):
        out = s.step(np.array([0.2, 0.2]), np.full(2, 0.1), np.zeros(2), np.zeros(2), np.zeros(2))
        assert out[0] == 0.0
    s.reset(np.array([0]))
    out = s.step(np.array([0.2, 0.2]), np.full(2, 0.1), np.zeros(2), np.zeros(2), np.zeros(2))
    assert out[0] == pytest.approx(4.0 / RATE)  # restarts from rest, acceleration-limited
    s.estop(1)  # a single row by index
    assert s.step(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))[1] == 0.0


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("which", ["v_adm", "x", "v", "f_int", "f_h"])
def test_non_finite_input_latches_a_safe_stop(which: str, bad: float) -> None:
    s = Safety(2, RATE, FREE)
    args = {"v_adm": 0.1, "x": 0.1, "v": 0.0, "f_int": 1.0, "f_h": 1.0}
    cols = {k: np.full(2, v) for k, v in args.items()}
    cols[which][1] = bad
    out = s.step(cols["v_adm"], cols["x"], cols["v"], cols["f_int"], cols["f_h"])
    assert out.tolist() == [0.1, 0.0]
    assert np.all(np.isfinite(s.energy_j))
    assert F.NONFINITE in SafetyFlag(int(s.flags[1])) and s.flags[0] == 0
    clean = {k: np.full(2, v) for k, v in args.items()}
    out = s.step(clean["v_adm"], clean["x"], clean["v"], clean["f_int"], clean["f_h"])
    assert out.tolist() == [0.1, 0.0]  # latched
    if which.startswith("f_") and np.isinf(bad):  # an infinite force is over the limit too
        assert F.FORCE_LIMIT in SafetyFlag(int(s.latched[1]))
    else:
        assert s.reasons[1] == "non-finite input"
    s.reset(np.array([1]))
    out = s.step(clean["v_adm"], clean["x"], clean["v"], clean["f_int"], clean["f_h"])
    assert out.tolist() == [0.1, 0.1]


def test_fault_stops_only_for_stopping_flags() -> None:
    s = Safety(1, RATE, FREE)
    s.fault(slice(None), F.LOG_FAULT, "disk full")
    v, flag = step(s, 0.1)
    assert v == 0.1 and F.LOG_FAULT in flag  # reported, not a stop
    s.fault(slice(None), F.ROBOT_FAULT, "robot state stopped arriving")
    v, flag = step(s, 0.1)
    assert v == 0.0 and F.ROBOT_FAULT in flag and s.reasons[0].startswith("robot state")


def test_order_clamp_then_rate_then_workspace_then_stop() -> None:
    s = Safety(1, RATE)
    dv = 4.0 / RATE
    v, flag = step(s, 5.0)  # clamped to 0.3, then rate-limited to one step
    assert v == pytest.approx(dv) and flag == F.VELOCITY_LIMIT | F.ACCELERATION_LIMIT
    v, flag = step(s, 5.0, x=0.46)  # workspace wins over the rate limit: blocked at once
    assert v == 0.0 and F.WORKSPACE in flag
    v, flag = step(s, -5.0, x=0.46, f_int=500.0)  # a stop overrides everything
    assert v == 0.0 and F.FORCE_LIMIT in flag


def test_passivity_observer_flags_energy_flowing_out() -> None:
    """F_int = 20 sin(w t), v = 0.02 sin(w t + 2 pi/3): mean power -0.1 W (out of the port)."""
    s = Safety(1, RATE, FREE)
    t = np.arange(1000) / RATE
    w = 2 * np.pi * 2.0
    f = 20.0 * np.sin(w * t)
    v = 0.02 * np.sin(w * t + 2 * np.pi / 3)
    flagged = []
    for k in range(len(t)):
        step(s, 0.0, v=v[k], f_int=f[k])
        flagged.append(F.PASSIVITY in SafetyFlag(int(s.flags[0])))
    energy = np.cumsum(f * v) / RATE
    assert s.energy_j[0] == pytest.approx(energy[-1])
    first = flagged.index(True)
    assert energy[first] < -0.05 and np.all(energy[:first] >= -0.05)
    assert not s.latched.any()  # flagged, not acted on
    s.reset_energy()
    step(s, 0.0)
    assert s.energy_j[0] == 0.0 and s.flags[0] == 0


@pytest.mark.parametrize("alpha", [1.0, 0.85])
def test_passivity_observer_quiet_for_a_passive_admittance(alpha: float) -> None:
    """A participant pushing and pulling an admittance whose output the robot follows."""
    rng = np.random.default_rng(0)
    n = 3000
    force = np.convolve(rng.normal(0.0, 30.0, n), np.ones(50) / 50, mode="same")
    s = Safety(1, RATE, FREE)
    ioac = IntegerOrderAdmittance(1, RATE)
    foac = FractionalOrderAdmittance(1, RATE)
    lowest = 0.0
    for k in range(n):
        f = one(force[k])
        if alpha == 1.0:
            v = ioac.step(f, one(50.0), one(300.0))
        else:
            v = foac.step(f, one(50.0), one(300.0), one(alpha))
        step(s, float(v[0]), v=float(v[0]), f_int=force[k])
        assert F.PASSIVITY not in SafetyFlag(int(s.flags[0]))
        lowest = min(lowest, float(s.energy_j[0]))
    assert lowest >= -1e-12 and s.energy_j[0] > 0.05


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"v_max_mps": 0.0}, "v_max_mps"),
        ({"a_max_mps2": float("nan")}, "a_max_mps2"),
        ({"f_max_n": -1.0}, "f_max_n"),
        ({"x_min_m": 0.5, "x_max_m": 0.4}, "x_min_m"),
    ],
)
def test_limits_are_validated(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(InputError, match=field):
        SafetyLimits(**kwargs)


@pytest.mark.parametrize(
    ("v_adm", "excess_m", "v_ref", "flagged"),
    [
        (0.01, -0.0001, 0.01, False),  # short of the limit: free
        (0.01, 0.0, 0.0, True),  # at the limit: nothing further in
        (-0.02, 0.0, -0.02, True),  # pulling out stays free
        (0.01, 0.0002, -0.04, True),  # past it: backed out, 200 /s x 0.2 mm
        (-0.05, 0.0002, -0.05, True),  # already pulling out faster than the wall asks
        (0.01, 0.01, -0.3, True),  # far past: backed out at no more than v_max
    ],
)
def test_depth_limit_blocks_motion_further_in_and_backs_out_past_it(
    v_adm: float, excess_m: float, v_ref: float, flagged: bool
) -> None:
    s = Safety(1, RATE, FREE)
    out = s.step(one(v_adm), one(0.2), one(0.0), one(5.0), one(20.0), one(excess_m))
    assert float(out[0]) == pytest.approx(v_ref)
    assert (F.DEPTH_LIMIT in SafetyFlag(int(s.flags[0]))) == flagged
    assert not s.latched[0]  # not a latched stop: it holds while the depth is past the limit


@pytest.mark.parametrize("at", ["minimum", "where"])
@pytest.mark.parametrize("xp", ["vector", "scalar"])
def test_an_estop_latched_mid_step_keeps_the_record_consistent(xp: str, at: str) -> None:
    """The channel thread latches an e-stop while the loop's `step` runs: early in it (the
    velocity clamp's `minimum`) or after the command is final (the energy's third `where`).
    The cycle's command and its recorded flags must agree: never ESTOP with a moving
    command (the clean-clone run caught such a record); from the next step, 0 with ESTOP."""
    from controller.xp import SCALAR, VECTOR

    base = VECTOR if xp == "vector" else SCALAR
    calls = {"n": 0, "armed": False}

    class LatchOnce(type(base)):  # type: ignore[misc]
        def _maybe(self, name: str) -> None:
            if calls["armed"] and name == at:
                calls["n"] += 1
                if at == "minimum" or calls["n"] == 3:
                    calls["armed"] = False
                    s.estop(0, reason="operator button")  # what the channel thread does

        def minimum(self, a: object, b: object) -> object:
            self._maybe("minimum")
            return super().minimum(a, b)

        def where(self, c: object, a: object, b: object) -> object:
            self._maybe("where")
            return super().where(c, a, b)

    s = Safety(1, RATE, FREE, xp=LatchOnce())
    args = (0.2, 0.1, 0.0, 0.0, 0.0)
    vals = [np.array([a]) for a in args] if xp == "vector" else list(args)
    s.step(*vals)
    calls["armed"] = True
    out = float(np.atleast_1d(s.step(*vals))[0])
    flags = int(np.atleast_1d(s.flags)[0])
    assert not calls["armed"]  # the latch did happen inside the step
    assert (out == 0.0) == bool(flags & F.ESTOP), (out, flags)
    out = float(np.atleast_1d(s.step(*vals))[0])
    assert out == 0.0 and int(np.atleast_1d(s.flags)[0]) & F.ESTOP
