"""`phrilab metrics`: the paper's metrics (Sec. 4.2) for one trial file.

    phrilab metrics --input trial.csv --json
    phrilab metrics --input trial.csv --window boxcar
    phrilab metrics --input studies/testing/trials/P01-01-C2.phtrial
    phrilab metrics --input exports/study-csv/samples.csv --trial 5      # or samples.parquet,
    phrilab metrics --input exports/study-parquet --trial 5              # or the export folder

CSV: a header row with columns t (s), v (m/s), f_h (N), f_int (N), label (idle, driving,
contact); other columns are ignored. An export's samples (CSV or Parquet) hold many trials:
--trial picks one by trial_id, segmented by the export's best onset labels as the trial table
is. Definitions and choices: docs/metrics.md.
"""

from __future__ import annotations

import argparse
import json

from analysis.metrics import METRIC_UNITS, PAPER, MetricsConfig, file_metrics


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--input",
        required=True,
        metavar="PATH",
        help="trial file (.csv, .phtrial), or an export's samples (.csv, .parquet, the folder)",
    )
    parser.add_argument(
        "--trial", type=int, metavar="ID", help="which trial of an export's samples (trial_id)"
    )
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
    values = file_metrics(args.input, config, trial=args.trial).to_dict()
    if args.json:
        print(json.dumps(values))
        return 0
    width = max(len(k) for k in values)
    for key, value in values.items():
        print(f"{key:<{width}}  {value:>12.6g} {METRIC_UNITS[key]}")
    return 0
