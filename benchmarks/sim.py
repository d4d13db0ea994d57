"""`phrilab bench sim`: real-time factor of the simulated paper-testing study (oracle labels).

    phrilab bench sim --json

Real-time factor = simulated seconds (sum over trials) / wall seconds, for the whole batched
study (12 participants x C1-C3 x 4) through the controller's loop code, on all CPUs.
"""

from __future__ import annotations

import argparse
import json


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper-testing")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per CPU)")
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from analysis.study import preset, simulate_study

    spec = preset(args.preset, seed=args.seed, labels="oracle", rate_hz=args.rate)
    result = simulate_study(spec, jobs=args.jobs)
    out = {
        "real_time_factor": result.simulated_s / result.wall_s,
        "trials": len(result.runs),
        "simulated_s": result.simulated_s,
        "wall_s": result.wall_s,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{out['trials']} trials, {out['simulated_s']:.0f} s simulated in "
            f"{out['wall_s']:.1f} s: real-time factor {out['real_time_factor']:.0f}x"
        )
    return 0
