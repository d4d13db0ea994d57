"""The feature ablation (paper Sec. 5: 65 % without F_h) under the selection protocol.

    python benchmarks/ablation.py --cache /tmp/studies --out /tmp/selection --config asinh+flip

Each subset of (v, F_int, F_h) is trained with one configuration of
`analysis.selection.CANDIDATES` (`--config`, the selected one) on the fitting participants
(P01-P07, the paper-training study itself) and scored on the held-out training participants
(P08-P14) and on the oracle-labelled testing study (paper-testing, seed 2: every model on the
same trials). The CLI equivalent of one row: `phrilab train --data T --features v,f_int ...`.
Models go to OUT/ablation (reused when there), the table to OUT/ablation.json and stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from analysis.cache import cached_trials
from analysis.rules import selection_figures
from analysis.selection import CANDIDATES, SELECTION_SEED, fit_model, score_model, selection_split
from analysis.study import preset
from benchmarks.select_model import delay_text, pct
from controller.sources import FEATURE_NAMES, FEATURES

SUBSETS = ("v,f_int,f_h", "v,f_int", "v,f_h", "f_int,f_h", "f_h", "f_int", "v")
SHORT = {full: short for short, full in FEATURE_NAMES.items()}


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| features | select raw % | select processed % | testing raw % | testing processed % "
        "C1 / C2 / C3 | testing delay D / C ms | false transitions / trial |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s, t = r["select"], r["testing"]
        by = " / ".join(pct(t["processed_by_condition"][c]) for c in ("C1", "C2", "C3"))
        delay = delay_text(t["delay_ms_median"])
        lines.append(
            f"| {r['features']} | {pct(s['raw_accuracy'])} | {pct(s['processed_accuracy'])} | "
            f"{pct(t['raw_accuracy'])} | {by} | {delay} | "
            f"{t['false_transitions_per_trial']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="folder for the simulated studies (outside the repo)")
    ap.add_argument("--out", required=True, help="folder for the models and the table")
    ap.add_argument("--config", required=True, choices=sorted(CANDIDATES))
    ap.add_argument("--subsets", default=";".join(SUBSETS), help="';'-separated feature lists")
    ap.add_argument("--train-seed", type=int, default=1)
    ap.add_argument("--testing-seed", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=0)
    args = ap.parse_args()
    from controller.sources import parse_features

    out = Path(args.out) / "ablation"
    out.mkdir(parents=True, exist_ok=True)
    fit, select = selection_split(args.cache, jobs=args.jobs, seed=SELECTION_SEED)
    testing = cached_trials(
        preset("paper-testing", seed=args.testing_seed), args.cache, jobs=args.jobs
    )
    rows = []
    for subset in (s for s in args.subsets.split(";") if s.strip()):
        features = parse_features(subset)
        base = CANDIDATES[args.config]
        cfg = replace(
            base,
            seed=args.train_seed,
            dataset=replace(base.dataset, features=features),
        )
        name = ",".join(SHORT[f] for f in features)
        print(f"training {name}", file=sys.stderr, flush=True)
        tag = "all" if features == FEATURES else name.replace(",", "_")
        model, _ = fit_model(f"{args.config}-{tag}", cfg, fit, out)
        sel, test = score_model(model, select), score_model(model, testing)
        row = {
            "features": name,
            "select": selection_figures(sel),
            "testing": {
                **selection_figures(test),
                "processed_by_condition": {
                    k: m.accuracy for k, m in test.processed.items() if k != "overall"
                },
            },
        }
        rows.append(row)
        print(markdown([row]).splitlines()[-1], file=sys.stderr, flush=True)
    doc = {"config": args.config, "testing_seed": args.testing_seed, "rows": rows}
    (Path(args.out) / "ablation.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(markdown(rows))


if __name__ == "__main__":
    main()
