"""Where a loop's slow cycles fall: per time window, compute p99 and the slow cycles counted by
their position in a repeating pattern of K cycles (cycle seq mod K).

    .venv/bin/phrilab bench loop --rate 500 --robot udp --seconds 60 --records cycles.npz
    .venv/bin/python benchmarks/cycle_pattern.py cycles.npz [--period 5] [--threshold-us 150]

A host that interrupts the CPU at a fixed rate (benchmarks/host_jitter.py) meets a loop at the
same positions of its cycle again and again: at 500 Hz a 400 Hz rhythm repeats every 10 ms, 5
cycles. If one of those meetings falls inside the compute window, one position of the 5 has
far more slow cycles than the others for as long as the phase holds (`locked`: the busiest
position holds more than half the window's slow cycles). Slow cycles spread evenly are noise
of another kind (load, stalls).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np


def pattern(
    compute_us: np.ndarray,
    seq: np.ndarray,
    t_s: np.ndarray,
    period: int = 5,
    threshold_us: float = 150.0,
    window_s: float = 10.0,
) -> list[dict[str, Any]]:
    """One row per window: start, cycles, p99, slow cycles by position, and whether locked."""
    rows = []
    t = t_s - t_s[0] if t_s.size else t_s
    start = 0.0
    while t.size and start <= t[-1]:
        m = (t >= start) & (t < start + window_s)
        if m.any():
            slow = (compute_us > threshold_us) & m
            by_pos = np.bincount(seq[slow] % period, minlength=period)
            total = int(by_pos.sum())
            rows.append(
                {
                    "t_s": start,
                    "cycles": int(m.sum()),
                    "p99_us": float(np.percentile(compute_us[m], 99)),
                    "slow": total,
                    "slow_by_position": by_pos.tolist(),
                    "locked": bool(total >= 10 and by_pos.max() > 0.5 * total),
                }
            )
        start += window_s
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", help="a `phrilab bench loop --records` file (.npz)")
    ap.add_argument("--period", type=int, default=5, help="pattern length, cycles")
    ap.add_argument("--threshold-us", type=float, default=150.0, help="a slow cycle's compute")
    ap.add_argument("--window-s", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.period < 1 or args.threshold_us <= 0 or args.window_s <= 0:
        ap.error("period must be >= 1, threshold and window > 0")
    try:
        data = np.load(args.records)
        compute, seq, t_s = data["compute"], data["seq"].astype(np.int64), data["t_s"]
    except (OSError, ValueError, KeyError) as exc:
        print(
            f"cycle_pattern: {args.records}: not a bench loop records file ({exc})", file=sys.stderr
        )
        return 2
    rows = pattern(compute, seq, t_s, args.period, args.threshold_us, args.window_s)
    if args.json:
        print(json.dumps({"p99_us": float(np.percentile(compute, 99)), "windows": rows}))
        return 0
    print(f"{compute.size} cycles, compute p99 {np.percentile(compute, 99):.0f} us")
    for r in rows:
        print(
            f"{r['t_s']:5.0f} s  p99 {r['p99_us']:5.0f} us  slow {r['slow']:4d}  by position "
            f"{r['slow_by_position']}" + ("  locked" if r["locked"] else "")
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
