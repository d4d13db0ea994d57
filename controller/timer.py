"""The loop's clock: one object owns the pacing and the timing statistics of every cycle, and
the controller's clock the records carry.

Self-paced (in-process simulation): `wait()` sleeps until the next cycle's scheduled start
(sleeping to just before it, then spinning the last microseconds for a precise start).
Robot-paced (the UDP peer, KUKA FRI): the robot's packets are the clock; `mark()` notes that
a packet started the cycle. `computing()` marks when the cycle's input has arrived (the
cycle's `t_s`), and `done()` closes the cycle: its compute time (input -> command and record
out), its start lateness, and whether it missed its deadline (finished after the next cycle
should have started). Loop code never sleeps or reads the clock itself.

Cache warming: with a `warm` callback the timer wakes `warm_lead_ns` before each cycle's start
(self-paced) or before the next packet is due (robot-paced, `prepare()`), runs the callback and
then waits as before: a dry run of the cycle's heaviest step brings back the caches the idle
period lost (figures: docs/benchmarks.md). The callback's own time is outside the cycle's
compute time; periods under twice the lead (fast simulations) are not warmed.

Tests drive it with a fake clock (`clock_ns` and `sleep_ns` arguments).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from controller.wire.status import TimingStats

HISTORY = 4096  # cycles kept for the rolling statistics
PHASE_TRACK_CYCLES = 16  # robot-paced: late this many cycles in a row -> follow the robot


def _sleep_ns(ns: int) -> None:
    time.sleep(ns / 1e9)


class CycleTimer:
    """Paces cycles of `period_s` and keeps per-cycle compute time and lateness."""

    def __init__(
        self,
        period_s: float,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
        sleep_ns: Callable[[int], None] = _sleep_ns,
        spin_ns: int = 150_000,
        time_scale: float = 1.0,
        warm: Callable[[], None] | None = None,
        warm_lead_ns: int = 300_000,
    ) -> None:
        if period_s <= 0 or time_scale <= 0:
            raise ValueError("period and time scale must be positive")
        if warm_lead_ns < 0 or spin_ns < 0:
            raise ValueError("spin and warm lead must be >= 0")
        self.period_ns = int(round(period_s * 1e9 / time_scale))
        self.rate_hz = 1.0 / period_s
        self.time_scale = time_scale
        self._clock, self._sleep, self._spin = clock_ns, sleep_ns, spin_ns
        # A period under twice the lead (a simulation run faster than real time) leaves no
        # idle time for the caches to go cold in: no warming, no CPU spent on it.
        self.warm = warm if self.period_ns >= 2 * warm_lead_ns else None
        self.warm_lead_ns = warm_lead_ns
        self._next = 0  # scheduled start of the next cycle
        self.start_ns = 0  # start of the current cycle
        self.compute_start_ns = 0  # when its input arrived
        self.lateness_ns = 0
        self.compute_ns = 0
        self.cycles = 0
        self.missed = 0
        self._late_run = 0  # robot-paced: packets in a row that came late
        self._late_min = 0  # the smallest delay among them, ns
        self._compute = np.zeros(HISTORY)
        self._late = np.zeros(HISTORY)
        self.origin_ns = clock_ns()  # the controller clock's zero

    def wait(self) -> int:
        """Sleep until the next scheduled start; returns the start time (ns)."""
        now = self._clock()
        first = self._next == 0
        if first:
            self._next = now
        target = self._next
        if self.warm is not None and not first:
            self._sleep_until(target - self.warm_lead_ns, now)
            self.warm()
            now = self._clock()
        if target - now > self._spin:
            self._sleep(target - now - self._spin)
        now = self._clock()
        while now < target:  # the last microseconds: spin for a precise start
            now = self._clock()
        return self._begin(now, target)

    def _sleep_until(self, t_ns: int, now: int) -> None:
        if t_ns > now:
            self._sleep(t_ns - now)

    def prepare(self) -> None:
        """Robot-paced loops, before waiting for the next packet: with a `warm` callback,
        sleep until `warm_lead_ns` before the packet is due (the schedule of `mark`) and
        warm. Without a callback, or before the first packet, nothing."""
        if self.warm is None or self.cycles == 0:
            return
        self._sleep_until(self._next - self.warm_lead_ns, self._clock())
        self.warm()

    def since_start_s(self) -> float:
        """Seconds since the current cycle started (robot-paced: since its packet arrived)."""
        return (self._clock() - self.start_ns) / 1e9

    def mark(self) -> int:
        """A robot packet started this cycle (robot-paced loops).

        The schedule follows the robot's phase: a packet earlier than expected moves it earlier
        at once (a packet is never early, only the rest of the path late), and when every one
        of PHASE_TRACK_CYCLES packets in a row is late, the robot's clock has moved (it slipped
        after a stall, or its crystal runs slow) and the schedule moves by the smallest of
        those delays. Lateness is then this process's (and the link's) delay, and a missed
        deadline means the command left after the next state was due."""
        now = self._clock()
        if self._next == 0 or now < self._next:
            self._next = now
        scheduled = self._next
        late = now - scheduled
        if late > 0:
            self._late_min = min(self._late_min, late) if self._late_run else late
            self._late_run += 1
            if self._late_run >= PHASE_TRACK_CYCLES:
                scheduled += self._late_min
                self._late_run = 0
        else:
            self._late_run = 0
        return self._begin(now, scheduled)

    def _begin(self, now: int, scheduled: int) -> int:
        self.start_ns = self.compute_start_ns = now
        self.lateness_ns = max(0, now - scheduled)
        self._next = scheduled + self.period_ns
        if now >= self._next:  # fell a whole cycle behind: re-anchor instead of bursting
            self._next = now + self.period_ns
        return now

    def computing(self) -> None:
        """The cycle's input has arrived: compute time counts from now (not the robot's I/O)."""
        self.compute_start_ns = self._clock()

    @property
    def t_s(self) -> float:
        """The controller clock at this cycle's input, s since the timer was made (scaled by
        the time scale: a simulation's time)."""
        return (self.compute_start_ns - self.origin_ns) / 1e9 * self.time_scale

    def compute_us(self) -> float:
        """This cycle's compute time so far (since its input arrived), us."""
        return (self._clock() - self.compute_start_ns) / 1e3

    def done(self) -> bool:
        """Close the cycle; True if it missed its deadline."""
        end = self._clock()
        self.compute_ns = end - self.compute_start_ns
        missed = end > self.start_ns - self.lateness_ns + self.period_ns
        i = self.cycles % HISTORY
        self._compute[i] = self.compute_ns / 1e3
        self._late[i] = self.lateness_ns / 1e3
        self.cycles += 1
        self.missed += missed
        return missed

    def stats(self) -> TimingStats:
        n = min(self.cycles, HISTORY)
        c, lt = self._compute[:n].copy(), self._late[:n].copy()
        if n == 0:
            c = lt = np.zeros(1)
        # Order statistics by partition: a fraction of np.percentile's cost (another thread
        # holds the interpreter while this runs, so it must be short).
        k = (len(c) - 1) // 2, int(round(0.99 * (len(c) - 1)))
        pc = np.partition(c, k)[list(k)]
        pl = np.partition(lt, k)[list(k)]
        return TimingStats(
            rate_hz=self.rate_hz,
            cycles=n,
            compute_p50_us=float(pc[0]),
            compute_p99_us=float(pc[1]),
            compute_max_us=float(c.max()),
            lateness_p50_us=float(pl[0]),
            lateness_p99_us=float(pl[1]),
            lateness_max_us=float(lt.max()),
            missed=self.missed,
            missed_fraction=self.missed / self.cycles if self.cycles else 0.0,
            total_cycles=self.cycles,
        )
