"""Controller time -> LSL time.

liblsl's `local_clock()` is `std::chrono::steady_clock`, which on Linux is CLOCK_MONOTONIC:
the clock `server.recorder.ClockMap` maps the controller's onto (the controller's own clock,
`time.perf_counter_ns`, is CLOCK_MONOTONIC too, started at its timer's creation). So a
record's LSL timestamp is ClockMap's estimate of when its cycle's input arrived, in seconds.
tests/test_lsl.py checks that local_clock() lies between two time.monotonic() reads.

The estimate: a record stamped t_s (the cycle's input) was written compute_us later and read
later still, so every read gives an upper bound on the controller clock's zero; the smallest
is kept (ClockMap). Its error is the shortest write-to-read delay seen (docs/lsl.md).
"""

from __future__ import annotations

import numpy as np

from server.recorder import ClockMap


class LslClock:
    """Controller clock (record t_s, s) -> LSL local_clock() seconds."""

    def __init__(self, time_scale: float) -> None:
        self.map = ClockMap(time_scale)

    def reset(self) -> None:
        """A new controller: a new zero."""
        self.map.reset()

    def observe(self, seen_ns: int, recs: np.ndarray) -> None:
        """`recs` (seq order, not empty) were read at `seen_ns` (CLOCK_MONOTONIC, ns)."""
        last = recs[-1]
        written = float(last["t_s"]) + float(last["compute_us"]) * 1e-6 * self.map.time_scale
        self.map.observe(seen_ns, written)

    @property
    def known(self) -> bool:
        return self.map.offset_ns is not None

    def seconds(self, t_s: np.ndarray) -> np.ndarray:
        """LSL times of controller times `t_s`, s (float64; call once `known`)."""
        return self.map.mono_s(t_s)
