"""`phrilab evaluate`: a classifier's accuracy, F1, confusion, detection delays and events.

    phrilab evaluate --model model.phm --data studies/testing --json
    phrilab evaluate --source rules --data studies/testing
    phrilab evaluate --source recorded --data studies/testing-rules
    phrilab evaluate --model model.phm --suite shift --cache /tmp/studies --json
    phrilab evaluate --source rules --suite shift --material board.json --json
    phrilab evaluate --source rules --rules old-rules.json --data studies/testing

Sources: `mlp` (the model file, run offline exactly as the loop runs it; the default when
--model is given), `rules` (the tuned rule baseline, controller/data/rules.json), `recorded`
(the raw labels the loop recorded). `--suite shift` simulates the domain-shift suite
(analysis/shift.py) instead of reading --data. Metrics, events and which samples count:
docs/classifier.md, analysis/evaluation.py.
"""

from __future__ import annotations

import argparse
import json
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    from analysis.shift import ShiftConfig

    parser.add_argument("--model", metavar="MODEL.phm", help="classifier model file")
    parser.add_argument("--data", metavar="DIR|URL", help="study folder or DB URL")
    parser.add_argument(
        "--source",
        choices=("mlp", "rules", "recorded"),
        help="where raw labels come from (default: mlp with --model, else an error)",
    )
    parser.add_argument(
        "--rules",
        metavar="RULES.json",
        help="with --source rules: a rules file (default: the tuned controller/data/rules.json)",
    )
    parser.add_argument(
        "--whole-trial", action="store_true", help="count the retract too (default: to RETRACT)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    d = ShiftConfig()
    suite = parser.add_argument_group("domain-shift suite (instead of --data)")
    suite.add_argument("--suite", choices=("shift",), help="simulate and evaluate a suite")
    suite.add_argument(
        "--seed", type=int, default=d.seed, help="the suite's study seed (%(default)s)"
    )
    suite.add_argument(
        "--participants", type=int, default=d.participants, help="per row (%(default)s)"
    )
    suite.add_argument(
        "--reps", type=int, default=d.reps, help="repetitions of C1-C3 per row (%(default)s)"
    )
    suite.add_argument(
        "--conditions",
        default=",".join(d.conditions),
        metavar="C1,C2",
        help="conditions of every row (%(default)s)",
    )
    suite.add_argument(
        "--material",
        action="append",
        metavar="FILE",
        help="unseen material file(s) for the material row(s) (default: the shipped foam)",
    )
    suite.add_argument(
        "--cache", metavar="DIR", help="keep the simulated studies there and reuse them"
    )
    suite.add_argument("--jobs", type=int, default=0, help="simulation processes (0: per CPU)")


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError

    source = args.source or ("mlp" if args.model else None)
    if source is None:
        raise InputError("give --model MODEL.phm, or --source rules|recorded")
    if source == "mlp" and not args.model:
        raise InputError("--source mlp needs --model MODEL.phm")
    if source != "mlp" and args.model:
        raise InputError(f"--model is only used with --source mlp, not {source}")
    if args.suite and args.data:
        raise InputError("--suite simulates its own studies: give --data or --suite, not both")
    if not args.suite and not args.data:
        raise InputError("give --data DIR|URL (or --suite shift)")
    if args.suite and source == "recorded":
        raise InputError("--source recorded needs --data: the suite's studies record oracle labels")
    if args.rules and source != "rules":
        raise InputError(f"--rules is only used with --source rules, not {source}")
    if not args.suite and args.material:
        raise InputError("--material is an option of --suite shift")

    from analysis.evaluation import (
        Labeller,
        evaluate,
        format_table,
        mlp_labeller,
        recorded_labeller,
        source_labeller,
    )
    from controller.mlp import load_model
    from controller.sources import RulesSource, load_rule_params, tuned_rule_params

    labeller: Labeller
    if source == "mlp":
        model = load_model(args.model)  # the rate is checked against each trial
        labeller = mlp_labeller(model)
    elif source == "rules":
        params = load_rule_params(args.rules) if args.rules else tuned_rule_params()
        labeller = source_labeller(lambda b, r: RulesSource(b, r, params))
    else:
        labeller = recorded_labeller
    if args.suite:
        from analysis.shift import ShiftConfig, format_suite, run_suite

        config = ShiftConfig(
            seed=args.seed,
            participants=args.participants,
            reps=args.reps,
            conditions=tuple(c.strip() for c in args.conditions.split(",") if c.strip()),
            materials=tuple(args.material or ()),
        )
        result = run_suite(
            config,
            labeller,
            source=source,
            cache=args.cache,
            jobs=args.jobs,
            progress=None if args.json else lambda m: print(m, file=sys.stderr, flush=True),
        )
        print(json.dumps(result) if args.json else format_suite(result))
        return 0

    from analysis.datasets import load_trials

    trials = load_trials(args.data, whole_trial=args.whole_trial)
    ev = evaluate(trials, labeller, source=source, whole_trial=args.whole_trial)
    if args.json:
        print(json.dumps(ev.to_json()))
        return 0
    print(f"{len(trials)} trials from {args.data}")
    print(format_table(ev))
    return 0
