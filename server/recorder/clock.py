"""The controller's clock mapped onto this machine's CLOCK_MONOTONIC."""

from __future__ import annotations

import math

import numpy as np


class ClockMap:
    """Controller clock -> CLOCK_MONOTONIC. The controller stamps `t_s = (now - t0) x scale`
    at the start of each cycle, so every observation `seen_ns - t_s / scale` is at least t0;
    the smallest seen is t0 plus the shortest stamp-to-read delay (~0.1 ms)."""

    def __init__(self, time_scale: float) -> None:
        self.time_scale = time_scale
        self.offset_ns: float | None = None

    def reset(self) -> None:
        """A new controller: a new t0."""
        self.offset_ns = None

    def observe(self, seen_ns: int, t_s: float) -> None:
        """A record stamped `t_s` (s) was read at `seen_ns` (CLOCK_MONOTONIC, ns)."""
        candidate = seen_ns - t_s * 1e9 / self.time_scale
        if self.offset_ns is None or candidate < self.offset_ns:
            self.offset_ns = candidate

    def mono_ns(self, t_s: float) -> int | None:
        """CLOCK_MONOTONIC of controller time `t_s`, ns (None before the first record)."""
        if self.offset_ns is None or not math.isfinite(t_s):
            return None
        return int(self.offset_ns + t_s * 1e9 / self.time_scale)

    def mono_s(self, t_s: np.ndarray) -> np.ndarray:
        """CLOCK_MONOTONIC of controller times `t_s` (s), s, float64 (call after a record)."""
        offset = self.offset_ns
        assert offset is not None, "no record observed yet"
        return (offset + np.asarray(t_s, dtype=np.float64) * 1e9 / self.time_scale) / 1e9
