"""The loop's clock (controller.timer) on a fake clock: pacing, lateness, missed deadlines,
the robot-paced schedule that follows the robot's phase, and cache warming."""

from __future__ import annotations

import pytest

from controller.timer import PHASE_TRACK_CYCLES, CycleTimer

US = 1_000
PERIOD_NS = 2_000 * US  # 500 Hz


class FakeClock:
    """Nanoseconds that move only when slept on, plus `tick` per reading (a spin ends)."""

    def __init__(self, start_ns: int = 10_000_000, tick_ns: int = 100) -> None:
        self.t = start_ns
        self.tick = tick_ns
        self.overshoot = 0  # added to the next sleep (a late wake-up)
        self.sleeps: list[tuple[int, int]] = []  # (woke at, slept for)

    def clock(self) -> int:
        self.t += self.tick
        return self.t

    def sleep(self, ns: int) -> None:
        assert ns > 0
        self.t += ns + self.overshoot
        self.overshoot = 0
        self.sleeps.append((self.t, ns))

    def advance(self, ns: int) -> None:
        self.t += ns


def timer(fake: FakeClock, **kw: object) -> CycleTimer:
    return CycleTimer(PERIOD_NS / 1e9, clock_ns=fake.clock, sleep_ns=fake.sleep, **kw)  # type: ignore[arg-type]


def run_cycle(t: CycleTimer, fake: FakeClock, work_ns: int, start: str = "wait") -> bool:
    t.wait() if start == "wait" else t.mark()
    t.computing()
    fake.advance(work_ns)
    return t.done()


def test_self_paced_cycles_start_on_schedule_and_time_the_work() -> None:
    fake = FakeClock()
    t = timer(fake)
    starts = []
    for _ in range(5):
        starts.append(t.wait())
        t.computing()
        fake.advance(300 * US)
        assert not t.done()
        assert t.compute_ns == pytest.approx(300 * US, abs=1 * US)
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    assert all(abs(g - PERIOD_NS) <= 1 * US for g in gaps), gaps
    assert t.lateness_ns < 1 * US
    # slept to just before each start, spun the last 150 us
    assert all(ns <= PERIOD_NS - 150 * US for _, ns in fake.sleeps)
    s = t.stats()
    assert s.total_cycles == 5 and s.missed == 0
    assert s.compute_p50_us == pytest.approx(300, abs=1)


def test_late_start_is_counted_and_an_overrun_is_a_missed_deadline() -> None:
    fake = FakeClock()
    t = timer(fake)
    run_cycle(t, fake, 100 * US)
    fake.overshoot = 400 * US  # the OS wakes the loop 400 us late
    t.wait()
    # the sleep ended 400 us late, 150 us before the start it aimed at: 250 us late
    assert t.lateness_ns == pytest.approx(250 * US, abs=2 * US)
    t.computing()
    fake.advance(1_500 * US)  # 250 late + 1500 work < 2000: still in time
    assert not t.done()
    t.wait()
    t.computing()
    fake.advance(2_100 * US)  # longer than a period
    assert t.done()
    assert t.stats().missed == 1


def test_falling_a_whole_cycle_behind_re_anchors_without_a_burst() -> None:
    fake = FakeClock()
    t = timer(fake)
    run_cycle(t, fake, 100 * US)
    fake.advance(5 * PERIOD_NS)  # a stall of five periods
    first = t.wait()
    second = t.wait()
    assert second - first >= PERIOD_NS - 1 * US  # one period later, not at once


def test_warm_runs_once_per_cycle_before_the_start_and_outside_the_compute_time() -> None:
    fake = FakeClock()
    calls: list[int] = []

    def warm() -> None:
        calls.append(fake.t)
        fake.advance(50 * US)  # the dry run's own time

    t = timer(fake, warm=warm, warm_lead_ns=300 * US)
    starts = []
    for _ in range(4):
        starts.append(t.wait())
        t.computing()
        fake.advance(200 * US)
        t.done()
        assert t.compute_ns == pytest.approx(200 * US, abs=1 * US)
    assert len(calls) == 3  # not before the first cycle: nothing to warm against yet
    for called, start in zip(calls, starts[1:], strict=True):
        assert 250 * US <= start - called <= 320 * US  # woke 300 us ahead, then waited
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    assert all(abs(g - PERIOD_NS) <= 1 * US for g in gaps)


def test_no_warming_when_the_period_leaves_no_idle_time() -> None:
    fake = FakeClock()
    calls: list[int] = []
    fast = CycleTimer(
        0.002,
        clock_ns=fake.clock,
        sleep_ns=fake.sleep,
        time_scale=5.0,
        warm=lambda: calls.append(1),
        warm_lead_ns=300 * US,
    )
    assert fast.warm is None  # 400 us periods
    for _ in range(5):
        run_cycle(fast, fake, 50 * US)
    assert calls == []
    real_time = timer(fake, warm=lambda: calls.append(1), warm_lead_ns=300 * US)
    assert real_time.warm is not None  # 2 ms periods


def test_warm_longer_than_its_lead_makes_the_start_late_not_the_compute() -> None:
    fake = FakeClock()
    t = timer(fake, warm=lambda: fake.advance(500 * US), warm_lead_ns=300 * US)
    run_cycle(t, fake, 100 * US)
    t.wait()
    assert t.lateness_ns == pytest.approx(200 * US, abs=2 * US)


class Robot:
    """Packets every `period` on the robot's own clock, `delay` after each send."""

    def __init__(self, fake: FakeClock, t: CycleTimer) -> None:
        self.fake, self.t = fake, t
        self.next_send = fake.t + 500 * US

    def cycle(
        self, delay_ns: int = 20 * US, work_ns: int = 100 * US, period: int = PERIOD_NS
    ) -> bool:
        arrival = self.next_send + delay_ns
        self.next_send += period
        self.t.prepare()
        if self.fake.t < arrival:
            self.fake.advance(arrival - self.fake.t)  # blocked in read_state until it arrives
        self.t.mark()
        self.t.computing()
        self.fake.advance(work_ns)
        return self.t.done()


def test_robot_paced_lateness_is_the_delay_past_the_robots_phase() -> None:
    fake = FakeClock()
    t = timer(fake)
    robot = Robot(fake, t)
    for delay in [20, 20, 35, 20, 90, 20]:
        robot.cycle(delay * US)
    lateness = t.lateness_ns
    assert lateness < 2 * US  # the last packet was on the phase of the earliest ones
    robot.cycle(420 * US)
    assert t.lateness_ns == pytest.approx(400 * US, abs=2 * US)
    assert t.stats().missed == 0


def test_robot_paced_schedule_follows_a_robot_that_slipped() -> None:
    fake = FakeClock()
    t = timer(fake)
    robot = Robot(fake, t)
    for _ in range(5):
        robot.cycle()
    robot.next_send += 1_500 * US  # the robot stalled and resynchronised its clock
    lates = []
    for _ in range(3 * PHASE_TRACK_CYCLES):
        robot.cycle(work_ns=800 * US)
        lates.append(t.lateness_ns)
    assert lates[0] == pytest.approx(1_500 * US, abs=2 * US)
    # followed after PHASE_TRACK_CYCLES cycles: lateness is back to zero, and 800 us of work
    # is no longer counted as missed against the old phase
    assert all(x < 2 * US for x in lates[PHASE_TRACK_CYCLES:])
    assert t.stats().missed < PHASE_TRACK_CYCLES


@pytest.mark.parametrize("ppm", [-1000, 1000])
def test_robot_paced_schedule_tracks_a_drifting_robot_clock(ppm: int) -> None:
    """A robot clock 0.1 % fast or slow: lateness stays small for ever, and a cycle that
    overruns the robot's period is still a missed deadline."""
    fake = FakeClock()
    t = timer(fake)
    robot = Robot(fake, t)
    period = PERIOD_NS + PERIOD_NS * ppm // 1_000_000
    lates = []
    for _ in range(2000):  # 4 s: 8 ms of drift, four periods
        robot.cycle(period=period)
        lates.append(t.lateness_ns)
    assert max(lates[100:]) < 2 * PERIOD_NS * abs(ppm) // 1_000_000 * PHASE_TRACK_CYCLES
    assert t.stats().missed == 0
    assert robot.cycle(work_ns=period + 100 * US, period=period)


def test_prepare_warms_ahead_of_the_next_packet_and_never_before_the_first() -> None:
    fake = FakeClock()
    calls: list[int] = []
    t = timer(fake, warm=lambda: calls.append(fake.t), warm_lead_ns=300 * US)
    t.prepare()
    assert calls == []  # no packet yet: nothing to warm against
    robot = Robot(fake, t)
    robot.cycle(delay_ns=0)
    robot.cycle(delay_ns=0)
    assert len(calls) == 1
    due = robot.next_send - PERIOD_NS
    assert 290 * US <= due - calls[0] <= 310 * US


def test_since_start_measures_from_the_packet() -> None:
    fake = FakeClock()
    t = timer(fake)
    t.mark()
    fake.advance(1_234 * US)
    assert t.since_start_s() == pytest.approx(1.234e-3, abs=1e-6)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError):
        CycleTimer(0.0)
    with pytest.raises(ValueError):
        CycleTimer(0.002, warm_lead_ns=-1)


def test_the_timer_is_the_controller_clock() -> None:
    """t_s is the time of the cycle's input since the timer was made (scaled for a sped-up
    simulation); compute_us counts from that input."""
    fake = FakeClock(tick_ns=0)
    t = timer(fake, time_scale=4.0)
    fake.advance(3 * PERIOD_NS)
    t.wait()
    fake.advance(50 * US)
    t.computing()
    assert t.t_s == pytest.approx((3 * PERIOD_NS + 50 * US) / 1e9 * 4.0)
    fake.advance(120 * US)
    assert t.compute_us() == pytest.approx(120.0)
    t.done()
    assert t.compute_ns == 120 * US
