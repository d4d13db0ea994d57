"""`phrilab stability`: critical damping b* of the Contact loop, and its stability map.

    phrilab stability --m 50 --alpha 0.85 --robot-bandwidth 60 --robot-delay 0.01 \\
        --human 2,20,300 --env 0,12000 --json
    phrilab stability --map stability_map.png --map-b 0,800 --map-m 5,100
    phrilab stability --plant cardboard --alpha 1 --json  # the simulated plant's own loop
    phrilab stability --plant plywood --alpha 1 --json    # ... on the training workpiece

The defaults are the values above. The IOAC (alpha = 1) b* is printed alongside for comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from analysis.stability import (
    ContactLoop,
    CriticalDamping,
    critical_damping,
    plot_stability_map,
)
from controller.errors import InputError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--m", type=float, default=50.0, help="admittance mass m, kg (50)")
    parser.add_argument(
        "--alpha",
        type=float,
        default=0.85,
        help="fractional order alpha in (0, 1]; 1 is the IOAC (0.85)",
    )
    parser.add_argument(
        "--robot-bandwidth",
        type=float,
        default=60.0,
        help="a of the robot velocity loop G(s) = a e^{-tau s}/(s + a), in rad/s (60)",
    )
    parser.add_argument("--robot-delay", type=float, default=0.01, help="tau of G(s), in s (0.01)")
    parser.add_argument(
        "--human",
        default="2,20,300",
        metavar="M_H,B_H,K_H",
        help="human arm m_h,b_h,k_h in kg, N s/m, N/m (2,20,300)",
    )
    parser.add_argument(
        "--env",
        default="0,12000",
        metavar="B_E,K_E",
        help="workpiece b_e,k_e in N s/m, N/m (0,12000)",
    )
    parser.add_argument(
        "--plant",
        metavar="MATERIAL",
        help="use the simulated plant's own robot, arm (nominal participant, "
        "with the drill's mass) and this material (plywood, cardboard, "
        "or a file) instead of --robot-*/--human/--env",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=500.0,
        help="loop rate for --plant: its zero-order hold adds half a cycle",
    )
    parser.add_argument(
        "--b-range",
        default="0,5000",
        metavar="LO,HI",
        help="damping range searched for b*, LO,HI in N s/m (0,5000)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--map",
        metavar="FILE.png",
        help="draw the stability map (IOAC and FOAC side by side) to FILE.png",
    )
    parser.add_argument(
        "--map-b", default="0,800", metavar="LO,HI", help="map damping axis, N s/m (0,800)"
    )
    parser.add_argument(
        "--map-m", default="5,100", metavar="LO,HI", help="map mass axis, kg (5,100)"
    )
    parser.add_argument(
        "--map-points",
        type=int,
        default=60,
        metavar="N",
        help="grid points along each map axis (60)",
    )


def _numbers(flag: str, text: str, count: int) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise InputError(f"{flag} must be {count} comma-separated numbers (got {text!r})")
    return values


def _summary(r: CriticalDamping | None) -> dict[str, object]:
    if r is None:
        return {"b_critical": None, "frequency_hz": None}
    return {"b_critical": r.b_critical_nspm, "frequency_hz": r.frequency_hz}


def run(args: argparse.Namespace) -> int:
    h = _numbers("--human", args.human, 3)
    e = _numbers("--env", args.env, 2)
    b_range = _numbers("--b-range", args.b_range, 2)
    if args.plant:
        from analysis.calibration import plant_contact_loop
        from controller.admittance import check_rate
        from controller.sim.material import load_material

        loop = plant_contact_loop(
            load_material(args.plant), m=args.m, alpha=args.alpha, rate_hz=check_rate(args.rate)
        )
    else:
        loop = ContactLoop(
            m_kg=args.m,
            alpha=args.alpha,
            robot_bandwidth_rad_s=args.robot_bandwidth,
            robot_delay_s=args.robot_delay,
            human=(h[0], h[1], h[2]),
            env=(e[0], e[1]),
        )
    result = critical_damping(loop, (b_range[0], b_range[1]))
    ioac: CriticalDamping | None = result
    ioac_error = None
    if loop.alpha != 1.0:
        try:
            ioac = critical_damping(dataclasses.replace(loop, alpha=1.0), (b_range[0], b_range[1]))
        except InputError as exc:
            ioac, ioac_error = None, str(exc)
    if args.map:
        if args.map_points < 2:
            raise InputError(f"--map-points must be >= 2 (got {args.map_points})")
        mb = _numbers("--map-b", args.map_b, 2)
        mm = _numbers("--map-m", args.map_m, 2)
        plot_stability_map(
            loop,
            np.linspace(mb[0], mb[1], args.map_points),
            np.linspace(mm[0], mm[1], args.map_points),
            args.map,
        )
    if args.json:
        out: dict[str, object] = {
            **_summary(result),
            "alpha": loop.alpha,
            "m": loop.m_kg,
            "robot_bandwidth_rad_s": loop.robot_bandwidth_rad_s,
            "robot_delay_s": loop.robot_delay_s,
            "human": list(loop.human),
            "env": list(loop.env),
            "b_range": list(b_range),
            "stable_intervals": [list(iv) for iv in result.stable_intervals_nspm],
            "unstable_roots_below": result.unstable_roots_below,
            "ioac": {**_summary(ioac), **({"error": ioac_error} if ioac_error else {})},
            "map": args.map,
        }
        print(json.dumps(out))
        return 0
    print(
        f"Contact loop: m = {loop.m_kg:g} kg, alpha = {loop.alpha:g}, "
        f"a = {loop.robot_bandwidth_rad_s:g} rad/s, tau = {loop.robot_delay_s:g} s, "
        f"human {loop.human}, env {loop.env}"
    )
    print(
        f"critical damping b* = {result.b_critical_nspm:.1f} N s/m "
        f"(crossing at {result.frequency_hz:.2f} Hz; stable for b* < b <= {b_range[1]:g})"
    )
    if loop.alpha != 1.0:
        if ioac is None:
            print(f"IOAC (alpha = 1): {ioac_error}")
        else:
            print(
                f"IOAC (alpha = 1): b* = {ioac.b_critical_nspm:.1f} N s/m "
                f"(crossing at {ioac.frequency_hz:.2f} Hz)"
            )
    if args.map:
        print(f"stability map written to {args.map}")
    return 0
