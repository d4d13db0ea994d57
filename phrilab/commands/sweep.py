"""`phrilab sweep`: a grid of simulated studies (docs/sweeps.md), resumable, local or on Ray.

    phrilab sweep sweep.toml --engine local --out sweeps/rpm
    phrilab sweep sweep.toml --engine ray --out sweeps/rpm --json
    phrilab sweep sweep.toml --engine ray --address 10.0.0.1:6379 --out sweeps/rpm

Writes OUT/cells/KEY.json per finished cell (a rerun computes only the missing ones),
OUT/cells.parquet (one row per cell and draw), OUT/sweep.json, OUT/report.html and
OUT/figures/effect-vs-PARAM.png/.svg. `--json` prints {"engine", "resumed", "cells":
[{"params", "key", "trials", "reference", "conditions", "effects", "draws"}]}, each cell's
part being analysis.study.draws_document of its draws.
"""

from __future__ import annotations

import argparse
import json
import sys

from analysis.sweep import ENGINES, load_sweep, run_sweep


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC.toml", help="the sweep: base, [vary] grid, draws")
    parser.add_argument("--engine", choices=ENGINES, default="local")
    parser.add_argument("--address", metavar="ADDR", help="a running Ray cluster (ray engine)")
    parser.add_argument("--out", required=True, metavar="DIR", help="new folder, or a sweep's")
    parser.add_argument(
        "--jobs", type=int, default=0, help="local engine: worker processes (0: one per CPU)"
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")


def run(args: argparse.Namespace) -> int:
    sweep = load_sweep(args.spec)  # every cell checked before any work
    from tqdm import tqdm

    bars: list[tqdm] = []

    def progress(done: int, total: int) -> None:
        if not bars:  # the first call gives the cells already done: they do not count to the ETA
            bars.append(
                tqdm(
                    total=total,
                    initial=done,
                    unit="cell",
                    desc=f"sweep ({args.engine})",
                    file=sys.stderr,
                    disable=args.json and not sys.stderr.isatty(),
                )
            )
        bars[0].update(done - bars[0].n)

    try:
        document = run_sweep(
            sweep, args.out, args.engine, args.address, jobs=args.jobs, progress=progress
        )
    finally:
        for bar in bars:
            bar.close()
    if args.json:
        print(json.dumps(document))
        return 0
    cells = document["cells"]
    print(
        f"{len(cells)} cells x {sweep.draws} draws ({document['resumed']} already done) "
        f"-> {args.out}/cells.parquet, report.html"
    )
    return 0
