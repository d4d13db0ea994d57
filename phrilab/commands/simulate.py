"""`phrilab simulate`: a whole simulated study, written as trial files plus a manifest.

    phrilab simulate --preset paper-testing --seed 1 --out studies/testing
    phrilab simulate --preset paper-training --seed 1 --out studies/training --json
    phrilab simulate --preset paper-testing --participants 2 --reps 1 --conditions C1,C3 \\
        --material cardboard --rpm 4500 --labels rules --rate 1000 --out /tmp/small
    phrilab simulate --preset paper-testing --conditions C1,F200,FO200 --population hesitant \
        --world sensor_noise_scale=3,bias_drift_scale=3,robot_bandwidth_scale=0.5 --out /tmp/w

    phrilab simulate --preset paper-testing --paired --draws 10 \
        --conditions C1,C2,C3,F200,FO200 --out /tmp/draws --json

`--world` sets the simulated world's parameters (analysis.study.WorldSpec, listed in
docs/simulation.md); `--json` prints per condition the population mean of the participants'
means of each metric, its 95 % "ci", "n" (valid trials), "n_participants", "excluded" (every
trial that does not count, with its reason) and "max_depth_mm", the deepest hole of the
condition's trials. `--paired` gives every condition the same intents and noise per
participant and repetition (common random numbers). `--draws N` simulates N independent
studies (seeds SEED..SEED+N-1) into OUT/draw-01.. and adds "effects": per metric and
condition the median and 2.5-97.5 % over draws of the change against C1 (analysis.study.
draws_document; OUT/draws.json, OUT/effects.png and .svg).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from analysis.study import (
    PRESETS,
    SUMMARY_KEYS,
    check_labels,
    draw_specs,
    parse_world,
    plan_study,
    preset,
    simulate_draws,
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
    parser.add_argument(
        "--paired",
        action="store_true",
        help="the same intent and noise seeds for a participant's repetition r of every "
        "condition (common random numbers)",
    )
    parser.add_argument(
        "--draws",
        type=int,
        metavar="N",
        help="N independent studies (seeds SEED..SEED+N-1) and their effects over draws",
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
        paired=args.paired or None,
    )
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"output folder {out} exists and is not empty (never overwritten)")
    specs = draw_specs(spec, 1 if args.draws is None else args.draws)
    plan_study(spec)  # every input checked before any work
    check_labels(spec.labels, spec.rate_hz)
    from tqdm import tqdm

    with tqdm(
        total=spec.participants * spec.reps * len(spec.conditions) * len(specs),
        unit="trial",
        desc="simulating",
        file=sys.stderr,
        disable=args.json and not sys.stderr.isatty(),
    ) as bar:

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

        if args.draws is not None:
            document = simulate_draws(spec, len(specs), out, jobs=args.jobs, progress=progress)
        else:
            result = simulate_study(spec, jobs=args.jobs, progress=progress)
    if args.draws is not None:
        return _report_draws(document, out, args.json)
    write_study(result, out)
    summary = summarize(result)
    if args.json:
        print(json.dumps({"trials": summary["trials"], "conditions": summary["conditions"]}))
        return 0
    print(
        f"{summary['trials']} trials ({summary['completed']} completed), "
        f"{result.simulated_s:.0f} s simulated in {result.wall_s:.1f} s -> {out}"
    )
    heads = (
        "condition",
        "n",
        "E_h drive J",
        "F_h drive N",
        "v drive m/s",
        "A_osc mm/s",
        "A_box mm/s",
        "A_steady mm/s",
    )
    print("  ".join(f"{h:>12}" for h in heads))
    for name, row in summary["conditions"].items():
        vals = [row[k] for k in SUMMARY_KEYS]
        cells = [name, str(row["n"])] + [
            "-" if v is None else (f"{v * 1000:.3f}" if k.startswith("peak") else f"{v:.4g}")
            for k, v in zip(SUMMARY_KEYS, vals, strict=True)
        ]
        print("  ".join(f"{c:>12}" for c in cells))
    for name, row in summary["conditions"].items():
        for e in row["excluded"]:
            print(f"excluded: {name} trial {e['trial']} ({e['participant']}): {e['reason']}")
    return 0


def _report_draws(document: dict[str, Any], out: Path, as_json: bool) -> int:
    if as_json:
        print(json.dumps(document))
        return 0
    ref = document["reference"]
    print(f"{len(document['draws'])} draws, {document['trials']} trials -> {out}")
    print(f"change against {ref}: median [2.5 %, 97.5 %] over draws")
    for key in SUMMARY_KEYS:
        for name, e in document["effects"][key].items():
            if name == ref or e["median"] is None:
                continue
            print(
                f"  {key:<40} {name:<6} {e['median']:+7.1%} [{e['low']:+7.1%}, {e['high']:+7.1%}]"
                f"  ({e['n']} draws)"
            )
    return 0
