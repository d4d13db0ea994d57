"""Select the classifier's training configuration on training-domain data only.

    python benchmarks/select_model.py --cache /tmp/studies --out /tmp/selection
    python benchmarks/select_model.py --cache /tmp/studies --out /tmp/selection --paper

Every candidate of `analysis.selection.CANDIDATES` (`--paper`: also the paper-exact
`paper_config()`, an hour or more on two cores) is trained on P01-P07 of the training-domain
study and scored on P08-P14 (held-out training participants); models go to OUT/models (a
model already there is reused, so a stopped run resumes), the table to OUT/selection.json and
stdout. The testing study is never read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from analysis.selection import (
    CANDIDATES,
    SELECTION_SEED,
    choose,
    paper_candidate,
    select_model,
    selection_spec,
    selection_split,
)


def pct(x: float | None) -> str:
    return "-" if x is None else f"{x * 100:.2f}"


def delay_text(d: dict[str, float | None]) -> str:
    """Median Driving / Contact delays, ms ("-" for none)."""
    return " / ".join("-" if d[k] is None else f"{d[k]:.0f}" for k in ("driving", "contact"))


def markdown(rows: list[dict[str, Any]], chosen: str) -> str:
    lines = [
        "| configuration | inner val % | select raw % | select processed % | "
        "delay D / C ms | false transitions / trial | early | epoch kept / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        delay = delay_text(r["delay_ms_median"])
        name = f"**{r['name']}** (chosen)" if r["name"] == chosen else r["name"]
        lines.append(
            f"| {name} | {pct(r['inner_validation_accuracy'])} | {pct(r['raw_accuracy'])} | "
            f"{pct(r['processed_accuracy'])} | {delay} | {r['false_transitions_per_trial']:.2f}"
            f" | {r['early_detections']} | {r['best_epoch']} / {r['epochs_run']} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="folder for the simulated studies (outside the repo)")
    ap.add_argument("--out", required=True, help="folder for the models and the table")
    ap.add_argument("--seed", type=int, default=SELECTION_SEED, help="training-study seed")
    ap.add_argument("--train-seed", type=int, default=1, help="every candidate's training seed")
    ap.add_argument("--only", help="comma-separated candidate names (default: all)")
    ap.add_argument("--paper", action="store_true", help="also the paper-exact configuration")
    ap.add_argument("--jobs", type=int, default=0)
    args = ap.parse_args()
    cands = dict(CANDIDATES)
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in wanted if n not in cands and n != "paper"]
        if unknown:
            ap.error(f"unknown candidate {unknown[0]!r} (of {', '.join(cands)}, paper)")
        cands = {n: c for n, c in cands.items() if n in wanted}
        if "paper" in wanted:
            cands.update(paper_candidate())
    if args.paper:
        cands.update(paper_candidate())
    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    fit, select = selection_split(args.cache, jobs=args.jobs, seed=args.seed)
    scored = select_model(
        fit,
        select,
        cands,
        seed=args.train_seed,
        models_dir=out / "models",
        progress=lambda m: print(m, file=sys.stderr, flush=True),
    )
    best = choose([s for s in scored if s.name != "paper"] or scored)
    spec = selection_spec(args.seed)
    rows = [s.row() for s in scored]
    doc = {
        "study": {"name": spec.name, "seed": spec.seed, "participants": spec.participants},
        "fit": sorted({t.participant for t in fit}),
        "select": sorted({t.participant for t in select}),
        "train_seed": args.train_seed,
        "chosen": best.name,
        "rows": rows,
        "configs": {s.name: s.config.to_dict() for s in scored},
    }
    name = "selection.json" if not args.only else f"selection-{args.only.replace(',', '_')}.json"
    (out / name).write_text(json.dumps(doc, indent=1) + "\n")
    print(markdown(rows, best.name))


if __name__ == "__main__":
    main()
