"""The paper's effects over independent study draws, before and after the study design
(docs/simulation.md, "The paper's effects over draws").

    .venv/bin/python benchmarks/effects.py --draws 10 --json > effects.json
    .venv/bin/python benchmarks/effects.py --draws 10 --participants 6 --conditions C1,C2,C3

For each design (unpaired, paired: `phrilab simulate --paired`) it simulates the draws
`analysis.study.draw_specs(spec, N)` (seeds SEED..SEED+N-1, as `phrilab simulate --draws`) over
one worker pool and summarises every draw twice: the old way (the mean over trials with
metrics, trials without them dropped) and the study's way (`analysis.study.summarize`:
participant means, exclusions listed). Per draw and condition the effect is the relative change
against C1; over draws the median and 2.5-97.5 % (`analysis.study.over_draws`). It also gives
the spread over draws of the C2 - C1 and C3 - C1 differences of the population means (J, m/s),
which common random numbers should shrink.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from analysis.study import (
    StudyResult,
    draw_specs,
    over_draws,
    preset,
    reference_condition,
    simulate_studies,
    summarize,
)

METRICS = (
    "effort_driving_j",
    "peak_osc_amplitude_contact_mps",
    "peak_osc_amplitude_contact_boxcar_mps",
)
"""The metrics of the goal: effort, and the oscillation peak under both FFT windows."""


def trial_means(result: StudyResult) -> dict[str, dict[str, float | None]]:
    """The old summary: per condition the mean over trials with metrics (the rest dropped)."""
    out: dict[str, dict[str, float | None]] = {}
    for c in result.plan.spec.conditions:
        ms = [
            m
            for t, m in zip(result.plan.trials, result.metrics, strict=True)
            if t.condition == c and m is not None
        ]
        out[c] = {}
        for k in METRICS:
            vals = [float(v) for m in ms if (v := m[k]) is not None]
            out[c][k] = float(np.mean(vals)) if vals else None
    return out


def _change(means: dict[str, dict[str, float | None]], key: str, c: str, ref: str) -> float | None:
    a, b = means[c][key], means[ref][key]
    return None if a is None or b is None or b == 0 else a / b - 1.0


def draw_record(result: StudyResult) -> dict[str, Any]:
    """One draw's figures: its design, seed, old and study means, and exclusions per condition."""
    summary = summarize(result)
    conditions = result.plan.spec.conditions
    return {
        "design": "paired" if result.plan.spec.paired else "unpaired",
        "seed": result.plan.spec.seed,
        "participants": result.plan.spec.participants,
        "reps": result.plan.spec.reps,
        "trial_means": trial_means(result),
        "participant_means": {
            c: {k: summary["conditions"][c][k] for k in METRICS} for c in conditions
        },
        "excluded": {c: len(summary["conditions"][c]["excluded"]) for c in conditions},
    }


def effects_over_draws(records: list[dict[str, Any]], reference: str) -> dict[str, Any]:
    """Per design: the effects over its draws (old and study summary) and the spread (sd over
    draws) of the differences of the population means against the reference."""
    out: dict[str, Any] = {}
    for design in ("unpaired", "paired"):
        per_draw = [r for r in records if r["design"] == design]
        if not per_draw:
            continue
        conditions = [c for c in per_draw[0]["participant_means"] if c != reference]
        out[design] = {
            "draws": len(per_draw),
            "seeds": [r["seed"] for r in per_draw],
            "excluded": sum(sum(r["excluded"].values()) for r in per_draw),
            "effects": {
                kind: {
                    k: {
                        c: over_draws([_change(d[kind], k, c, reference) for d in per_draw])
                        for c in conditions
                    }
                    for k in METRICS
                }
                for kind in ("trial_means", "participant_means")
            },
            "sd_of_difference": {
                k: {
                    c: float(
                        np.std(
                            [
                                d["participant_means"][c][k] - d["participant_means"][reference][k]
                                for d in per_draw
                            ],
                            ddof=1,
                        )
                    )
                    if len(per_draw) > 1
                    else None
                    for c in conditions
                }
                for k in METRICS
            },
        }
    return out


def measure(
    name: str,
    seed: int,
    draws: int,
    conditions: tuple[str, ...],
    participants: int | None,
    reps: int | None,
    jobs: int,
    log: Path | None = None,
) -> list[dict[str, Any]]:
    """Every draw of both designs over one worker pool, interleaved (unpaired d, paired d, ...)
    so a run cut short has as many of each; each record appended to `log` (JSON lines) when
    its draw is done."""
    base = preset(name, seed=seed, conditions=conditions, participants=participants, reps=reps)
    specs = [
        s
        for pair in zip(
            draw_specs(replace(base, paired=False), draws),
            draw_specs(replace(base, paired=True), draws),
            strict=True,
        )
        for s in pair
    ]
    records = []
    t0 = time.perf_counter()
    for result in simulate_studies(specs, jobs):
        record = draw_record(result)
        records.append(record)
        if log is not None:
            with log.open("a", encoding="utf-8") as f:
                f.write(json.dumps(record) + "\n")
        print(
            f"{record['design']} seed {record['seed']}: {len(records)}/{len(specs)} studies, "
            f"{time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )
    return records


LABELS = {
    "effort_driving_j": "E_h^tot Driving",
    "peak_osc_amplitude_contact_mps": "A_f^max Contact, Hann",
    "peak_osc_amplitude_contact_boxcar_mps": "A_f^max Contact, plain FFT",
}


def _cell(e: dict[str, Any]) -> str:
    if e["median"] is None:
        return "-"
    return f"{e['median']:+.0%} [{e['low']:+.0%}, {e['high']:+.0%}]".replace("%", " %")


def markdown(figures: dict[str, Any]) -> str:
    """The before/after table: per metric and condition, the median [2.5 %, 97.5 %] change."""
    columns = [
        ("before: unpaired, means over trials", "unpaired", "trial_means"),
        ("unpaired, participant means", "unpaired", "participant_means"),
        ("after: paired, participant means", "paired", "participant_means"),
    ]
    columns = [c for c in columns if c[1] in figures]
    ref = figures["reference"]
    head = ["metric", "vs " + ref] + [c[0] for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    first = figures[columns[0][1]]["effects"][columns[0][2]]
    for key in METRICS:
        for c in first[key]:
            cells = [_cell(figures[d]["effects"][kind][key][c]) for _, d, kind in columns]
            lines.append("| " + " | ".join([LABELS[key], c, *cells]) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="paper-testing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--participants", type=int, default=None)
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--conditions", default="C1,C2,C3")
    p.add_argument("--jobs", type=int, default=0)
    p.add_argument("--log", type=Path, help="append each draw's figures here (JSON lines)")
    p.add_argument("--from-log", type=Path, help="summarise this log instead of simulating")
    p.add_argument("--json", action="store_true")
    p.add_argument("--markdown", action="store_true", help="print docs/simulation.md's table")
    args = p.parse_args()
    conditions = tuple(c.strip() for c in args.conditions.split(","))
    if args.from_log is not None:
        lines = args.from_log.read_text(encoding="utf-8").splitlines()
        records = [json.loads(line) for line in lines if line.strip()]
    else:
        records = measure(
            args.preset,
            args.seed,
            args.draws,
            conditions,
            args.participants,
            args.reps,
            args.jobs,
            args.log,
        )
    reference = reference_condition(list(records[0]["participant_means"]))
    figures = {"reference": reference, **effects_over_draws(records, reference)}
    if args.json:
        print(json.dumps(figures, indent=1))
        return
    if args.markdown:
        print(markdown(figures), end="")
        return
    rows = [
        ("before (unpaired, trial means)", "unpaired", "trial_means"),
        ("unpaired, participant means", "unpaired", "participant_means"),
        ("after (paired, participant means)", "paired", "participant_means"),
    ]
    for design in ("unpaired", "paired"):
        if design in figures:
            d = figures[design]
            print(f"{design}: {d['draws']} draws (seeds {d['seeds']}), {d['excluded']} excluded")
    for key in METRICS:
        for c in figures.get("paired", figures.get("unpaired", {}))["effects"]["trial_means"][key]:
            for label, design, kind in rows:
                if design not in figures:
                    continue
                e = figures[design]["effects"][kind][key][c]
                if e["median"] is None:
                    continue
                print(
                    f"{key:38} {c:4} {label:34} {e['median']:+7.1%} "
                    f"[{e['low']:+7.1%}, {e['high']:+7.1%}]"
                )
    if "paired" in figures and "unpaired" in figures:
        for key in METRICS:
            for c, sd in figures["paired"]["sd_of_difference"][key].items():
                before = figures["unpaired"]["sd_of_difference"][key][c]
                print(f"sd over draws of {c} - {reference}, {key}: unpaired {before}, paired {sd}")


if __name__ == "__main__":
    main()
