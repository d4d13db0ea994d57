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
    RulesSource,
    RuleThresholds,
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


def _ema_samples_to_cross(step: float, threshold: float, smooth_s: float) -> int:
    """Samples until an exponential smoother fed a step of `step` exceeds `threshold`:
    s_n = step (1 - (1 - k)^n) with k = 1 - exp(-T / tau)."""
    k = 1.0 - math.exp(-1.0 / (RATE * smooth_s))
    return math.floor(math.log(1.0 - threshold / step) / math.log(1.0 - k)) + 1


@pytest.mark.parametrize(
    "v, f_int, f_h, label, threshold",
    [
        (0.0, 0.0, 0.0, IDLE, None),
        (0.0, 0.5, 0.5, IDLE, None),  # a light touch below the grip force
        (0.0, 6.0, 6.0, DRIVING, ("f_h", 2.0)),  # grip: |F_h| > 2 N
        (-0.05, 0.0, 0.0, DRIVING, ("v", 0.01)),  # moving: |v| > 10 mm/s
        (0.0, -6.0, -6.0, DRIVING, ("f_h", 2.0)),  # pulling back counts as driving
        (0.002, 10.0, 40.0, CONTACT, ("sep", 5.0)),  # F_h - F_int > 5 N: the workpiece resists
    ],
)
def test_rules_thresholds_on_synthetic_steps(
    v: float, f_int: float, f_h: float, label: int, threshold: tuple[str, float] | None
) -> None:
    th = RuleThresholds()
    src = RulesSource(1, RATE, th)
    out = []
    for _ in range(200):  # 0.4 s = 20 smoothing time constants
        src.update(obs(v=v, f_int=f_int, f_h=f_h))
        out.append(int(src.raw[0]))
    assert out[-1] == label
    assert src.valid[0]
    assert src.probs[0].tolist() == [float(c == label) for c in range(3)]
    if threshold is not None:
        name, level = threshold
        step = {"f_h": abs(f_h), "v": abs(v), "sep": f_h - f_int}[name]
        n = _ema_samples_to_cross(step, level, th.smooth_s)
        assert out.index(label) == n - 1  # sample n (1-based) is the first over the threshold


def test_rules_batched_rows_and_reset() -> None:
    src = RulesSource(3, RATE)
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


def test_rule_thresholds_are_validated() -> None:
    with pytest.raises(InputError, match="grip_n"):
        RuleThresholds(grip_n=0.0)
    with pytest.raises(InputError, match="smooth_s"):
        RuleThresholds(smooth_s=float("nan"))
    d = RulesSource(1, RATE, RuleThresholds(separation_n=8.0)).describe()
    assert d["source"] == "rules" and d["separation_n"] == 8.0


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
