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
        out[c] = {
            k: float(np.mean(vals)) if (vals := [m[k] for m in ms if m[k] is not None]) else None
            for k in METRICS
        }
    return out


def _change(means: dict[str, dict[str, float | None]], key: str, c: str, ref: str) -> float | None:
    a, b = means[c][key], means[ref][key]
    return None if a is None or b is None or b == 0 else a / b - 1.0


def measure(
    name: str,
    seed: int,
    draws: int,
    conditions: tuple[str, ...],
    participants: int | None,
    reps: int | None,
    jobs: int,
    designs: tuple[str, ...] = ("unpaired", "paired"),
) -> dict[str, Any]:
    """Per design: every draw's means (old and study summary) and the effects over draws."""
    ref = reference_condition(conditions)
    out: dict[str, Any] = {"preset": name, "seed": seed, "draws": draws, "reference": ref}
    for design in designs:
        spec = preset(
            name,
            seed=seed,
            conditions=conditions,
            participants=participants,
            reps=reps,
            paired=design == "paired",
        )
        t0 = time.perf_counter()
        per_draw: list[dict[str, Any]] = []
        for result in simulate_studies(draw_specs(spec, draws), jobs):
            summary = summarize(result)
            study = {c: {k: summary["conditions"][c][k] for k in METRICS} for c in conditions}
            per_draw.append(
                {
                    "seed": result.plan.spec.seed,
                    "trial_means": trial_means(result),
                    "participant_means": study,
                    "excluded": {c: len(summary["conditions"][c]["excluded"]) for c in conditions},
                }
            )
            print(f"{design}: draw {len(per_draw)}/{draws}", file=sys.stderr)
        effects: dict[str, Any] = {}
        for summary_kind in ("trial_means", "participant_means"):
            effects[summary_kind] = {
                k: {
                    c: over_draws([_change(d[summary_kind], k, c, ref) for d in per_draw])
                    for c in conditions
                    if c != ref
                }
                for k in METRICS
            }
        spread = {
            k: {
                c: float(
                    np.std(
                        [
                            d["participant_means"][c][k] - d["participant_means"][ref][k]
                            for d in per_draw
                        ],
                        ddof=1,
                    )
                )
                for c in conditions
                if c != ref
            }
            for k in METRICS
        }
        out[design] = {
            "wall_s": time.perf_counter() - t0,
            "participants": spec.participants,
            "reps": spec.reps,
            "per_draw": per_draw,
            "effects": effects,
            "sd_of_difference": spread,
        }
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="paper-testing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--participants", type=int, default=None)
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--conditions", default="C1,C2,C3")
    p.add_argument("--jobs", type=int, default=0)
    p.add_argument("--designs", default="unpaired,paired", help="unpaired, paired or both")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    conditions = tuple(c.strip() for c in args.conditions.split(","))
    figures = measure(
        args.preset,
        args.seed,
        args.draws,
        conditions,
        args.participants,
        args.reps,
        args.jobs,
        tuple(d.strip() for d in args.designs.split(",")),
    )
    if args.json:
        print(json.dumps(figures, indent=1))
        return
    rows = [
        ("before (unpaired, trial means)", "unpaired", "trial_means"),
        ("unpaired, participant means", "unpaired", "participant_means"),
        ("after (paired, participant means)", "paired", "participant_means"),
    ]
    for key in METRICS:
        for c in [c for c in conditions if c != figures["reference"]]:
            for label, design, kind in rows:
                e = figures[design]["effects"][kind][key][c]
                if e["median"] is None:
                    continue
                print(
                    f"{key:38} {c:6} {label:34} {e['median']:+7.1%} "
                    f"[{e['low']:+7.1%}, {e['high']:+7.1%}]"
                )
    for key in METRICS:
        for c, sd in figures["paired"]["sd_of_difference"][key].items():
            before = figures["unpaired"]["sd_of_difference"][key][c]
            print(f"sd over draws of {c} - C1, {key}: unpaired {before:.4g}, paired {sd:.4g}")


if __name__ == "__main__":
    main()
