"""`phrilab label`: suggested subtask onsets (automatic labels) for every trial of a study.

    phrilab label --data studies/testing
    phrilab label --data sqlite:///phrilab.db --json

Where the trials have ground truth (simulated), the onset errors (suggestion - truth) are
reported too. The detectors and their thresholds: analysis/labels.py, docs/classifier.md.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR|URL", help="study folder or DB URL")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from analysis.datasets import load_trials
    from analysis.labels import onset_report

    trials = load_trials(args.data, whole_trial=True)
    report: dict[str, Any] = onset_report([(t.key, t.records) for t in trials])
    if args.json:
        print(json.dumps(report))
        return 0

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:+.0f}"

    def s(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    print(f"{'trial':<28} {'driving s':>10} {'contact s':>10} {'err d ms':>9} {'err c ms':>9}")
    for t in report["trials"]:
        err = t["error_ms"]
        print(
            f"{t['key']:<28} {s(t['driving']):>10} {s(t['contact']):>10} "
            f"{ms(err.get('driving')):>9} {ms(err.get('contact')):>9}"
        )
    for name, stats in report["errors_ms"].items():
        if stats["n"]:
            print(
                f"{name}: onset error median {stats['median']:+.0f} ms, |error| p90 "
                f"{stats['abs_p90']:.0f} ms, max {stats['abs_max']:.0f} ms over {stats['n']} "
                f"trials, {stats['missed']} not found"
            )
    return 0
