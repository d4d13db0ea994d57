"""Software tare (controller.tare): offsets from the mean of recent raw readings."""

from __future__ import annotations

import pytest

from controller.tare import STILL_MPS, TARE_WINDOW_S, Tare
from controller.wire.commands import CommandRefused

RATE = 1000.0  # a window of 250 readings: an even count for the alternating load


def test_tare_takes_the_mean_of_still_readings_and_replaces_its_offsets() -> None:
    tare = Tare(RATE)
    n = int(TARE_WINDOW_S * RATE)
    with pytest.raises(CommandRefused, match="not enough readings"):
        tare.tare(0)
    for k in range(n):
        tare.add(k, 0.0, 2.0 + (0.5 if k % 2 else -0.5), -1.0)
    assert tare.tare(n) == pytest.approx((2.0, -1.0))
    # Raw readings unchanged: a second tare gives the same offsets (they replace, not add).
    assert tare.tare(n) == pytest.approx((2.0, -1.0))
    assert (tare.bias_int_n, tare.bias_h_n) == tare.bias_n


def test_tare_is_refused_while_the_robot_moves() -> None:
    tare = Tare(RATE)
    n = int(TARE_WINDOW_S * RATE)
    for k in range(n):
        tare.add(k, 2 * STILL_MPS if k == 7 else 0.0, 1.0, 1.0)
    with pytest.raises(CommandRefused, match="while the robot moves"):
        tare.tare(n)
    assert tare.bias_n == (0.0, 0.0)
