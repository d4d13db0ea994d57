"""`phrilab evaluate`: a classifier's accuracy, F1, confusion and detection delays on trials.

    phrilab evaluate --model model.phm --data studies/testing --json
    phrilab evaluate --source rules --data studies/testing
    phrilab evaluate --source recorded --data studies/testing-rules

Sources: `mlp` (the model file, run offline exactly as the loop runs it; the default when
--model is given), `rules` (the threshold baseline), `recorded` (the raw labels the loop
recorded). Metrics and which samples count: docs/classifier.md, analysis/evaluation.py.
"""

from __future__ import annotations

import argparse
import json


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", metavar="MODEL.phm", help="classifier model file")
    parser.add_argument("--data", required=True, metavar="DIR|URL", help="study folder or DB URL")
    parser.add_argument(
        "--source",
        choices=("mlp", "rules", "recorded"),
        help="where raw labels come from (default: mlp with --model, else an error)",
    )
    parser.add_argument(
        "--whole-trial", action="store_true", help="count the retract too (default: to RETRACT)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError

    source = args.source or ("mlp" if args.model else None)
    if source is None:
        raise InputError("give --model MODEL.phm, or --source rules|recorded")
    if source == "mlp" and not args.model:
        raise InputError("--source mlp needs --model MODEL.phm")
    if source != "mlp" and args.model:
        raise InputError(f"--model is only used with --source mlp, not {source}")

    from analysis.datasets import load_trials
    from analysis.evaluation import (
        Labeller,
        evaluate,
        format_table,
        mlp_labeller,
        recorded_labeller,
        source_labeller,
    )
    from controller.mlp import load_model
    from controller.sources import RulesSource

    labeller: Labeller
    if source == "mlp":
        model = load_model(args.model)  # the rate is checked against each trial
        labeller = mlp_labeller(model)
    elif source == "rules":
        labeller = source_labeller(lambda b, r: RulesSource(b, r))
    else:
        labeller = recorded_labeller
    trials = load_trials(args.data, whole_trial=args.whole_trial)
    result = evaluate(trials, labeller, source=source, whole_trial=args.whole_trial)
    if args.json:
        print(json.dumps(result.to_json()))
        return 0
    print(f"{len(trials)} trials from {args.data}")
    print(format_table(result))
    return 0
