"""`phrilab metrics`: the paper's metrics (Sec. 4.2) for one trial file.

    phrilab metrics --input trial.csv --json
    phrilab metrics --input trial.csv --window boxcar

CSV: a header row with columns t (s), v (m/s), f_h (N), f_int (N), label (idle, driving,
contact); other columns are ignored. Definitions and choices: docs/metrics.md.
"""

from __future__ import annotations

import argparse
import json

from analysis.metrics import METRIC_UNITS, PAPER, MetricsConfig, file_metrics


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, metavar="PATH", help="trial file (.csv)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--band",
        nargs=2,
        type=float,
        metavar=("LOW_HZ", "HIGH_HZ"),
        default=PAPER.band_hz,
        help="oscillation band, Hz (default: %(default)s)",
    )
    parser.add_argument(
        "--window",
        choices=("hann", "boxcar"),
        default=PAPER.window,
        help="FFT window for the oscillation spectrum (default: %(default)s)",
    )
    parser.add_argument(
        "--min-contact-s",
        type=float,
        default=PAPER.min_contact_s,
        help="shortest Contact segment accepted, s (default: %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    config = MetricsConfig(
        band_hz=(args.band[0], args.band[1]),
        window=args.window,
        min_contact_s=args.min_contact_s,
    )
    values = file_metrics(args.input, config).to_dict()
    if args.json:
        print(json.dumps(values))
        return 0
    width = max(len(k) for k in values)
    for key, value in values.items():
        print(f"{key:<{width}}  {value:>12.6g} {METRIC_UNITS[key]}")
    return 0
