"""What the machine takes from a real-time loop's CPU: a spinning probe records every gap in
its own time, and finds whether the gaps come at a fixed rate that beats with the loop.

    .venv/bin/python benchmarks/host_jitter.py [--cpu 1] [--seconds 3] [--threshold-us 15] [--json]

The probe runs on one CPU at SCHED_FIFO (if granted) and reads the clock in a tight loop; a
gap longer than the threshold is time the CPU did something else (an interrupt, a VM exit,
the host running another guest). Spinning at FIFO priority for a whole second would trip the
kernel's RT throttling (a 50 ms stop, which is the kernel's and not the machine's), so it
spins in 0.8 s bursts with 0.2 s sleeps. It prints the gap count and durations, and for the
gaps longer than `--periodic-us` the period at which they come (the candidate period, in
0.1 ms steps from 0.5 to 20 ms, on which their phases line up best; 1.0 = all at one phase).

On this 2-core VM (docs/architecture.md): 360-760 gaps a second, 25-45 us typical and up to
200-650 us; the guest's own 250 Hz tick, and host-side gaps of 40-200 us at a fixed rate that
/proc/interrupts does not show (400 Hz in one hour, 1 kHz in another). A loop at 500 Hz meets
them at the same points of its cycle (every 10 ms for 400 Hz, every cycle for 1 kHz): whether
such a point falls inside its compute window decides its compute p99 for as long as the
phase holds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Any

import numpy as np

BURST_S = 0.8
REST_S = 0.2


def spin(seconds: float, threshold_ns: int) -> tuple[np.ndarray, float]:
    """Gaps (start ns, length ns) over `seconds` of spinning, and the seconds spun."""
    pc = time.perf_counter_ns
    gaps: list[tuple[int, int]] = []
    spun = 0.0
    left = seconds
    while left > 0:
        burst = min(BURST_S, left)
        start = last = pc()
        end = start + int(burst * 1e9)
        while last < end:
            now = pc()
            if now - last > threshold_ns:
                gaps.append((last, now - last))
            last = now
        spun += (last - start) / 1e9
        left -= burst
        if left > 0:
            time.sleep(REST_S)
    return np.array(gaps, dtype=np.int64).reshape(-1, 2), spun


def phase_concentration(times_ns: np.ndarray, period_ns: float) -> float:
    """|mean of exp(i 2 pi t / period)|: 1 when every event is at one phase of the period."""
    if times_ns.size == 0:
        return 0.0
    phase = 2 * np.pi * np.mod(times_ns.astype(np.float64), period_ns) / period_ns
    return float(np.abs(np.exp(1j * phase).mean()))


def dominant_period_ms(
    times_ns: np.ndarray, lo_ms: float = 1.0, hi_ms: float = 20.0
) -> tuple[float, float]:
    """(period, concentration) of the best-aligned candidate period from lo to hi ms (0.1 ms
    steps). Of periods that align nearly as well (within 0.05), the shortest: a period's
    multiples align its events too."""
    candidates = np.round(np.arange(lo_ms, hi_ms + 1e-9, 0.1), 1)
    scores = np.array([phase_concentration(times_ns, p * 1e6) for p in candidates])
    if scores.size == 0 or times_ns.size < 3:
        return math.nan, 0.0
    best = scores.max()
    pick = int(np.flatnonzero(scores >= best - 0.05)[0])
    return float(candidates[pick]), float(scores[pick])


def summarize(gaps: np.ndarray, spun_s: float, periodic_ns: int) -> dict[str, Any]:
    lengths_us = gaps[:, 1] / 1e3 if gaps.size else np.zeros(0)
    big = gaps[gaps[:, 1] > periodic_ns, 0] if gaps.size else np.zeros(0, dtype=np.int64)
    period, conc = dominant_period_ms(big)
    pct = (
        dict(
            zip(
                ("p50", "p99", "max"),
                (float(v) for v in np.percentile(lengths_us, [50, 99, 100])),
                strict=True,
            )
        )
        if lengths_us.size
        else {"p50": math.nan, "p99": math.nan, "max": math.nan}
    )
    return {
        "seconds": spun_s,
        "gaps": int(gaps.shape[0]),
        "gaps_per_s": gaps.shape[0] / spun_s if spun_s else math.nan,
        "gap_us": pct,
        "stolen_fraction": float(gaps[:, 1].sum() / 1e9 / spun_s) if gaps.size and spun_s else 0.0,
        "long_gaps": int(big.size),
        "long_gap_period_ms": period,
        "long_gap_phase_concentration": conc,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu", type=int, default=None, help="CPU to probe (default: the last)")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--threshold-us", type=float, default=15.0, help="a gap is longer than this")
    ap.add_argument("--periodic-us", type=float, default=40.0, help="gaps checked for a period")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (0 < args.seconds <= 600 and args.threshold_us > 0 and args.periodic_us > 0):
        ap.error("seconds must be in (0, 600], thresholds > 0")
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if args.cpu is None else args.cpu
    if cpu not in cpus:
        ap.error(f"CPU {cpu} is not available (allowed: {cpus})")
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
        policy = "SCHED_FIFO 40"
    except (OSError, AttributeError) as exc:
        policy = f"SCHED_OTHER (FIFO refused: {exc})"
    gaps, spun = spin(args.seconds, int(args.threshold_us * 1e3))
    out = {"cpu": cpu, "policy": policy, **summarize(gaps, spun, int(args.periodic_us * 1e3))}
    if args.json:
        print(json.dumps(out))
    else:
        g = out["gap_us"]
        print(
            f"cpu {cpu} ({policy}), {out['seconds']:.1f} s: {out['gaps']} gaps > "
            f"{args.threshold_us:g} us ({out['gaps_per_s']:.0f}/s, "
            f"{out['stolen_fraction'] * 100:.2f} % of the time), p50 {g['p50']:.0f} us, "
            f"p99 {g['p99']:.0f} us, max {g['max']:.0f} us; "
            f"{out['long_gaps']} gaps > {args.periodic_us:g} us, best period "
            f"{out['long_gap_period_ms']:.1f} ms (phase concentration "
            f"{out['long_gap_phase_concentration']:.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
