"""`phrilab simulate`: a whole simulated study, written as trial files plus a manifest.

    phrilab simulate --preset paper-testing --seed 1 --out studies/testing
    phrilab simulate --preset paper-training --seed 1 --out studies/training --json
    phrilab simulate --preset paper-testing --participants 2 --reps 1 --conditions C1,C3 \\
        --material cardboard --rpm 4500 --labels rules --rate 1000 --out /tmp/small
    phrilab simulate --preset paper-testing --conditions C1,F200,FO200 --population hesitant \
        --world sensor_noise_scale=3,bias_drift_scale=3,robot_bandwidth_scale=0.5 --out /tmp/w

`--world` sets the simulated world's parameters (analysis.study.WorldSpec, listed in
docs/simulation.md); `--json` prints per condition the metrics' means and "max_depth_mm", the
deepest hole of the condition's trials.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from analysis.study import (
    PRESETS,
    SUMMARY_KEYS,
    check_labels,
    parse_world,
    plan_study,
    preset,
    simulate_study,
    summarize,
    write_study,
)
from controller.drivers.sim import PARTICIPANTS
from controller.errors import InputError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper-testing", help=f"one of {', '.join(PRESETS)}")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder")
    parser.add_argument("--participants", type=int, metavar="N")
    parser.add_argument("--reps", type=int, metavar="R", help="repetitions of each condition")
    parser.add_argument("--conditions", metavar="C1,C2", help="condition names (library)")
    parser.add_argument("--material", metavar="NAME|FILE", help="plywood, cardboard or a file")
    parser.add_argument("--rpm", type=float, help="spindle speed")
    parser.add_argument(
        "--labels", metavar="oracle|rules|MODEL", help="subtask source in the loop (oracle)"
    )
    parser.add_argument("--rate", type=float, metavar="HZ", help="loop rate: 500 or 1000")
    parser.add_argument("--surface", type=float, metavar="M", help="workpiece distance, m")
    parser.add_argument(
        "--profile", choices=PARTICIPANTS, help="participants: drawn, or the fast one"
    )
    parser.add_argument(
        "--population", metavar="NAME", help="participants' population: testing, training, hesitant"
    )
    parser.add_argument(
        "--world",
        metavar="KEY=VALUE,...",
        help="world parameters, e.g. motor_whole_trial=false,sensor_noise_scale=3 "
        "(docs/simulation.md)",
    )
    parser.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per CPU)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    conditions = None
    if args.conditions is not None:
        conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
        if not conditions:
            raise InputError("--conditions: give at least one condition name")
    spec = preset(
        args.preset,
        seed=args.seed,
        participants=args.participants,
        reps=args.reps,
        conditions=conditions,
        material=args.material,
        rpm=args.rpm,
        labels=args.labels,
        rate_hz=args.rate,
        surface_m=args.surface,
        profile=args.profile,
        population=args.population,
        world=None if args.world is None else parse_world(args.world),
    )
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"output folder {out} exists and is not empty (never overwritten)")
    plan_study(spec)  # every input checked before any work
    check_labels(spec.labels, spec.rate_hz)
    from tqdm import tqdm

    with tqdm(
        total=spec.participants * spec.reps * len(spec.conditions),
        unit="trial",
        desc="simulating",
        file=sys.stderr,
        disable=args.json and not sys.stderr.isatty(),
    ) as bar:

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

        result = simulate_study(spec, jobs=args.jobs, progress=progress)
    write_study(result, out)
    summary = summarize(result)
    if args.json:
        print(json.dumps({"trials": summary["trials"], "conditions": summary["conditions"]}))
        return 0
    print(
        f"{summary['trials']} trials ({summary['completed']} completed), "
        f"{result.simulated_s:.0f} s simulated in {result.wall_s:.1f} s -> {out}"
    )
    heads = ("condition", "n", "E_h drive J", "F_h drive N", "v drive m/s", "A_osc mm/s")
    print("  ".join(f"{h:>12}" for h in heads))
    for name, row in summary["conditions"].items():
        vals = [row[k] for k in SUMMARY_KEYS]
        cells = [name, str(row["n"])] + [
            "-" if v is None else (f"{v * 1000:.3f}" if k.startswith("peak") else f"{v:.4g}")
            for k, v in zip(SUMMARY_KEYS, vals, strict=True)
        ]
        print("  ".join(f"{c:>12}" for c in cells))
    return 0
