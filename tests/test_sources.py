"""Subtask sources and the signal window (controller/sources.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.errors import InputError
from controller.sources import (
    FEATURES,
    Observation,
    OracleSource,
    RuleParams,
    RulesSource,
    SignalWindow,
)
from controller.subtask import CONTACT, DRIVING, IDLE


def obs(
    batch: int = 1,
    *,
    t: float = 0.0,
    x: float = 0.0,
    v: float | list[float] = 0.0,
    f_int: float | list[float] = 0.0,
    f_h: float | list[float] = 0.0,
    truth: list[int] | None = None,
) -> Observation:
    def col(value: float | list[float]) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), (batch,)).copy()

    return Observation(
        t_s=col(t),
        x_m=col(x),
        v_mps=col(v),
        f_int_n=col(f_int),
        f_h_n=col(f_h),
        truth=np.array(truth if truth is not None else [-1] * batch, dtype=np.int8),
    )


def test_oracle_is_one_hot_ground_truth() -> None:
    src = OracleSource(4)
    src.update(obs(4, truth=[IDLE, DRIVING, CONTACT, -1]))
    assert src.valid.tolist() == [True, True, True, False]
    assert src.raw.tolist() == [IDLE, DRIVING, CONTACT, -1]
    expected = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=np.float32)
    assert np.array_equal(src.probs, expected)
    src.update(obs(4, truth=[CONTACT, -1, IDLE, DRIVING]))  # nothing left over from before
    assert np.array_equal(src.probs, expected[[2, 3, 0, 1]])
    assert src.describe() == {"source": "oracle"}


RATE = 500.0


# The shape of the previous fixed baseline: no spread cue, a speed cue, 40 ms windows.
STEP_RULE = RuleParams(
    contact_window_s=0.04,
    contact_on_n=5.0,
    contact_off_n=5.0,
    grip_window_s=0.04,
    grip_on_n=2.0,
    grip_off_n=2.0,
    spread_n=None,
    moving_mps=0.01,
)


@pytest.mark.parametrize(
    "v, f_int, f_h, label",
    [
        (0.0, 0.0, 0.0, IDLE),
        (0.0, 0.5, 0.5, IDLE),  # a light touch below the grip force
        (0.0, 6.0, 6.0, DRIVING),  # grip: |F_h| > 2 N
        (-0.05, 0.0, 0.0, DRIVING),  # moving: |v| > 10 mm/s
        (0.0, -6.0, -6.0, DRIVING),  # pulling back counts as driving
        (0.002, 10.0, 40.0, CONTACT),  # F_h - F_int > 5 N: the workpiece resists
    ],
)
def test_rules_on_constant_inputs(v: float, f_int: float, f_h: float, label: int) -> None:
    src = RulesSource(1, RATE, STEP_RULE)
    out = []
    for _ in range(100):
        src.update(obs(v=v, f_int=f_int, f_h=f_h))
        out.append(int(src.raw[0]))
    # trailing means over fewer samples at the start: a constant input is its own mean
    assert out == [label] * 100
    assert src.valid[0]
    assert src.probs[0].tolist() == [float(c == label) for c in range(3)]


def test_rules_trailing_window_delays_a_step_by_half_its_length() -> None:
    src = RulesSource(1, RATE, STEP_RULE)  # 20-sample windows at 500 Hz
    for _ in range(50):
        src.update(obs())
    out = []
    for _ in range(30):  # a 4 N grip: the 20-sample mean passes 2 N after 11 samples
        src.update(obs(f_int=4.0, f_h=4.0))
        out.append(int(src.raw[0]))
    assert out.index(DRIVING) == 10 and out[10:] == [DRIVING] * 20


def test_rules_spread_cue_sees_tremor_without_a_mean_force() -> None:
    p = RuleParams(spread_window_s=0.1, spread_n=0.2, grip_on_n=5.0, grip_off_n=5.0)
    src = RulesSource(2, RATE, p)
    for k in range(200):  # row 1: a 0.5 N 10 Hz tremor around 0 N
        tremor = 0.5 * math.sin(2 * math.pi * 10 * k / RATE)
        src.update(obs(2, f_int=[0.0, tremor], f_h=[0.0, tremor]))
    assert src.raw.tolist() == [IDLE, DRIVING]


def test_rules_batched_rows_and_reset() -> None:
    src = RulesSource(3, RATE, STEP_RULE)
    for _ in range(100):
        src.update(obs(3, v=[0.0, 0.05, 0.0], f_int=[0.0, 3.0, 10.0], f_h=[0.0, 3.0, 40.0]))
    assert src.raw.tolist() == [IDLE, DRIVING, CONTACT]
    src.reset(np.array([2]))
    src.update(obs(3, v=[0.0, 0.05, 0.0], f_int=[0.0, 3.0, 0.0], f_h=[0.0, 3.0, 0.0]))
    assert src.raw.tolist() == [IDLE, DRIVING, IDLE]


def test_rules_non_finite_input_is_invalid() -> None:
    src = RulesSource(2, RATE)
    src.update(obs(2, v=[0.0, float("nan")], f_h=[0.0, 1.0]))
    assert src.valid.tolist() == [True, False]
    src = RulesSource(1, RATE)
    src.update(obs(f_int=float("inf")))
    assert not src.valid[0]


def test_rule_params_describe_the_source() -> None:
    with pytest.raises(InputError, match="contact_window_s"):
        RuleParams(contact_window_s=float("nan"))
    d = RulesSource(1, RATE, RuleParams(contact_on_n=8.0, contact_off_n=4.0)).describe()
    assert d["source"] == "rules" and d["contact_on_n"] == 8.0 and d["contact_off_n"] == 4.0


def test_signal_window_is_oldest_first_across_the_wrap() -> None:
    length, batch = 5, 2
    w = SignalWindow(batch, length)
    assert not w.full.any()
    for n in range(1, 13):  # wraps the ring twice
        w.push(obs(batch, v=[n, -n], f_int=[10 * n, -10 * n], f_h=[100 * n, -100 * n]))
        view = w.view()
        assert view.shape == (batch, length, len(FEATURES))
        kept = list(range(max(1, n - length + 1), n + 1))
        tail = view[0, length - len(kept) :]
        assert tail[:, 0].tolist() == kept  # v, oldest first
        assert tail[:, 1].tolist() == [10 * k for k in kept]  # F_int
        assert tail[:, 2].tolist() == [100 * k for k in kept]  # F_h
        assert view[1, -1].tolist() == [-n, -10 * n, -100 * n]
        assert np.all(view[0, : length - len(kept)] == 0.0)  # before the first push: zeros
        assert w.full.tolist() == [n >= length] * batch


def test_signal_window_view_is_contiguous_without_copy() -> None:
    w = SignalWindow(3, 60)
    for n in range(77):
        w.push(obs(3, v=float(n)))
    view = w.view()
    assert not view.flags.owndata  # a view into the ring, not a copy
    assert all(view[r].flags.c_contiguous for r in range(3))  # each row's (60, 3) block
    assert SignalWindow(1, 60).view().flags.c_contiguous  # B = 1: the whole window
    assert view[0, :, 0].tolist() == [float(n) for n in range(17, 77)]


def test_signal_window_reset_rows() -> None:
    w = SignalWindow(2, 4)
    for n in range(6):
        w.push(obs(2, v=float(n + 1)))
    w.reset(np.array([1]))
    assert w.count.tolist() == [6, 0]
    assert np.all(w.view()[1] == 0.0) and w.view()[0, -1, 0] == 6.0
