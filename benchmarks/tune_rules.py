"""Tune the rule baseline on the training domain only and (with --write) ship it.

    python benchmarks/tune_rules.py --cache /tmp/studies --write --json tune.json

The data are those of the MLP's selection (analysis.selection): paper-training with 14
participants (seed 1); the grid is scored on P01-P07 (raw accuracy, `analysis.rules`), its best
rules re-scored on P08-P14 (processed accuracy), the winner written to
controller/data/rules.json with what it was tuned on. Prints the selection table (markdown;
--json FILE writes every candidate's figures). The audit's rule (issue 12) and the rule shipped
before are references.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from analysis.rules import RuleGrid, tune_rules
from analysis.selection import SELECTION_SEED, selection_spec, selection_split
from controller.sources import RULES_FILE, RuleParams

REFERENCES = {
    # issue 12's three-threshold rule
    "audit rule": RuleParams(),
    # the rule phrilab shipped before (its 20 ms smoother as a 40 ms trailing mean)
    "previous rule": RuleParams(
        contact_window_s=0.04,
        contact_on_n=5.0,
        contact_off_n=5.0,
        grip_window_s=0.04,
        grip_on_n=2.0,
        grip_off_n=2.0,
        spread_n=None,
        moving_mps=0.01,
    ),
}


def pct(x: float | None) -> str:
    return "-" if x is None else f"{x * 100:.2f}"


def describe(p: dict[str, Any]) -> str:
    spread = "off" if p["spread_n"] is None else f"{p['spread_n']:g} N/{p['spread_window_s']:g} s"
    moving = "off" if p["moving_mps"] is None else f"{p['moving_mps']:g} m/s"
    return (
        f"C {p['contact_on_n']:g}/{p['contact_off_n']:g} N {p['contact_window_s']:g} s; "
        f"grip {p['grip_on_n']:g}/{p['grip_off_n']:g} N {p['grip_window_s']:g} s; "
        f"spread {spread}; v {moving}"
    )


def markdown(result: dict[str, Any], shown: int = 10) -> str:
    """The selection table of `TuneResult.to_dict()`: the best rules, then the references."""
    head = (
        "| rule (Contact on/off, window; grip on/off, window; spread; speed) | fit raw % | "
        "select raw % | select processed % | delay D / C ms | false transitions / trial | "
        "early |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]

    def line(name: str, row: dict[str, Any]) -> str:
        d = row["delay_ms_median"]
        delay = " / ".join("-" if d[k] is None else f"{d[k]:.0f}" for k in ("driving", "contact"))
        return (
            f"| {name} | {pct(row['fit_raw_accuracy'])} | {pct(row['raw_accuracy'])} | "
            f"{pct(row['processed_accuracy'])} | {delay} | "
            f"{row['false_transitions_per_trial']:.2f} | {row['early_detections']} |"
        )

    for i, row in enumerate(result["candidates"][:shown]):
        mark = "**chosen**" if i == 0 else str(i + 1)
        lines.append(line(f"{mark}: {describe(row['params'])}", row))
    for name, row in result["references"].items():
        lines.append(line(f"{name}: {describe(row['params'])}", row))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="folder for the simulated studies (outside the repo)")
    ap.add_argument("--seed", type=int, default=SELECTION_SEED, help="training-study seed")
    ap.add_argument("--top", type=int, default=25, help="rules re-scored on selection trials")
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--write", action="store_true", help="write controller/data/rules.json")
    ap.add_argument("--json", metavar="FILE", help="also write the whole result there as JSON")
    args = ap.parse_args()
    fit, select = selection_split(args.cache, jobs=args.jobs, seed=args.seed)
    result = tune_rules(
        fit,
        select,
        RuleGrid(),
        top=args.top,
        references=REFERENCES,
        progress=lambda m: print(m, file=sys.stderr),
    )
    if args.write:
        spec = selection_spec(args.seed)
        doc = {
            "format": "phrilab-rules",
            "params": result.chosen.to_dict(),
            "tuned_on": {
                "study": f"{spec.name}, seed {spec.seed}, {spec.participants} participants "
                f"({', '.join(spec.conditions)}, {spec.material}, {spec.rpm:g} rpm, "
                f"population {spec.population})",
                "fit": sorted({t.participant for t in fit}),
                "select": sorted({t.participant for t in select}),
                "grid_size": result.grid_size,
                "by": "benchmarks/tune_rules.py",
            },
            "selection": result.candidates[0].row(),
        }
        path = Path(str(resources.files("controller").joinpath(RULES_FILE)))
        path.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {path}", file=sys.stderr)
    doc = result.to_dict()
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    print(markdown(doc))


if __name__ == "__main__":
    main()
