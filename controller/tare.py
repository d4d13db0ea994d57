"""Software tare of both force sensors: offsets subtracted from F_int and F_h.

The loop keeps the last TARE_WINDOW_S of (v, F_int, F_h) readings; `tare` sets the offsets
to their mean forces, refused while the robot moves or before the window is full.
"""

from __future__ import annotations

import numpy as np

from controller.wire.commands import CommandRefused

TARE_WINDOW_S = 0.25
STILL_MPS = 0.001  # |v| above this anywhere in the window: the robot moves, no tare


class Tare:
    """Offsets (`bias_int_n`, `bias_h_n`) and the recent readings they are taken from."""

    def __init__(self, rate_hz: float) -> None:
        self._recent = np.zeros((max(2, int(TARE_WINDOW_S * rate_hz)), 3))
        self.bias_int_n = 0.0
        self.bias_h_n = 0.0

    @property
    def bias_n(self) -> tuple[float, float]:
        return (self.bias_int_n, self.bias_h_n)

    def add(self, cycle: int, v_mps: float, f_int_n: float, f_h_n: float) -> None:
        """This cycle's raw reading (before the offsets)."""
        self._recent[cycle % len(self._recent)] = (v_mps, f_int_n, f_h_n)

    def tare(self, cycles: int) -> tuple[float, float]:
        """Zero both sensors at their mean over the window (`cycles`: readings added so
        far); the new offsets, N. CommandRefused while moving or too early."""
        recent = self._recent
        if np.abs(recent[:, 0]).max() > STILL_MPS:
            raise CommandRefused("cannot tare while the robot moves")
        if cycles < len(recent):
            raise CommandRefused("not enough readings yet to tare")
        if not np.isfinite(recent).all():
            raise CommandRefused("cannot tare: a force reading failed in the last 0.25 s")
        mean = recent[:, 1:].mean(axis=0)  # of raw readings: the offsets replace the old ones
        self.bias_int_n, self.bias_h_n = float(mean[0]), float(mean[1])
        return self.bias_n
