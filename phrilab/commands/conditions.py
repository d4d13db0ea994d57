"""`phrilab conditions`: list the shipped admittance conditions, or validate a condition file.

    phrilab conditions
    phrilab conditions --json
    phrilab conditions --check my-conditions.toml

Subtask tables print as idle/driving/contact, distance schedules as start -> contact. `--json`
prints the canonical snapshots ({"conditions": [...]}, loadable as a condition file).
"""

from __future__ import annotations

import argparse
import json

from controller.conditions import PARAMETERS, Condition, library, load_conditions


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--list", action="store_true", help="list the shipped library (the default)"
    )
    parser.add_argument(
        "--check",
        metavar="FILE",
        help="validate a JSON or TOML condition file and print its conditions",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the canonical snapshots as one JSON object"
    )


def _values(c: Condition, parameter: str) -> str:
    vals = c.values(parameter)
    if len(set(vals)) == 1:
        return f"{vals[0]:g}"
    sep = " -> " if c.schedule == "distance" else "/"
    return sep.join(f"{v:g}" for v in vals)


def _table(conditions: dict[str, Condition]) -> list[str]:
    header = ["name", "controller", "schedule", *PARAMETERS, "t_w", "ramp"]
    rows = []
    for c in conditions.values():
        ramped = c.schedule == "subtask"
        rows.append(
            [
                c.name,
                c.controller,
                c.schedule,
                *(_values(c, p) for p in PARAMETERS),
                f"{1000 * c.t_w_s:g} ms" if ramped else "-",
                c.ramp if ramped else "-",
            ]
        )
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip()
        for r in [header, *rows]
    ]
    lines.append(
        "m in kg s^(alpha-1), b in N s/m; subtask tables idle/driving/contact, "
        "distance schedules start -> contact"
    )
    descriptions = [f"{c.name}: {c.description}" for c in conditions.values() if c.description]
    return lines + ([""] + descriptions if descriptions else [])


def run(args: argparse.Namespace) -> int:
    conditions = load_conditions(args.check) if args.check else library()
    if args.json:
        print(json.dumps({"conditions": [c.to_dict() for c in conditions.values()]}))
        return 0
    if args.check:
        print(f"{args.check}: {len(conditions)} valid condition(s)")
    print("\n".join(_table(conditions)))
    return 0
