"""The paper's effects over independent study draws, measured the old way, for a checkout
without `phrilab simulate --draws` (docs/simulation.md, "The paper's effects").

    PYTHONPATH=/path/to/old/checkout .venv/bin/python benchmarks/effects.py --draws 10 --json

Draw d (0-based) is the study `preset(PRESET, seed=SEED + d)`, as `phrilab simulate --draws`
numbers them. Per draw and condition the effect is the relative change against C1 of the mean
over trials with metrics (trials without them dropped, as `summarize` did before it reported
participant means and exclusions); the oscillation peak under both FFT windows (`--window`
of `phrilab metrics`). Over draws: median and the 2.5-97.5 % percentiles (numpy's linear
interpolation), the same summary `phrilab simulate --draws` gives. It uses only
`analysis.study.preset/simulate_study` and `analysis.metrics`, so it runs on older code.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from analysis.metrics import MetricsConfig, signals_from_records, signals_metrics
from analysis.study import preset, simulate_study
from controller.errors import InputError

WINDOWS = {
    "peak_osc_amplitude_contact_mps": "hann",
    "peak_osc_amplitude_contact_boxcar_mps": "boxcar",
}


def trial_means(result: Any) -> dict[str, dict[str, Any]]:
    """Per condition: the mean over trials with metrics of the effort and both oscillation
    peaks, and how many trials had none."""
    configs = {"hann": MetricsConfig(window="hann"), "boxcar": MetricsConfig(window="boxcar")}
    rows: dict[str, dict[str, list[float]]] = {}
    dropped: dict[str, int] = {}
    for trial, run in zip(result.plan.trials, result.runs, strict=True):
        cell = rows.setdefault(trial.condition, {k: [] for k in ("effort_driving_j", *WINDOWS)})
        dropped.setdefault(trial.condition, 0)
        try:
            signals = signals_from_records(run.records)
            m = {w: signals_metrics(signals, c) for w, c in configs.items()}
        except InputError:
            dropped[trial.condition] += 1
            continue
        cell["effort_driving_j"].append(m["hann"].effort_driving_j)
        for key, w in WINDOWS.items():
            cell[key].append(m[w].peak_osc_amplitude_contact_mps)
    return {
        c: {k: float(np.mean(v)) for k, v in cell.items()} | {"dropped": dropped[c]}
        for c, cell in rows.items()
    }


def measure(name: str, seed: int, draws: int, conditions: tuple[str, ...], jobs: int) -> Any:
    per_draw: list[dict[str, Any]] = []
    for d in range(draws):
        spec = preset(name, seed=seed + d, conditions=conditions)
        means = trial_means(simulate_study(spec, jobs=jobs))
        per_draw.append({"seed": seed + d, "means": means})
    effects: dict[str, dict[str, dict[str, float]]] = {}
    for key in ("effort_driving_j", *WINDOWS):
        effects[key] = {}
        for c in conditions:
            change = [d["means"][c][key] / d["means"]["C1"][key] - 1.0 for d in per_draw]
            lo, mid, hi = np.percentile(change, [2.5, 50.0, 97.5])
            effects[key][c] = {"median": float(mid), "low": float(lo), "high": float(hi)}
    return {"draws": per_draw, "effects": effects}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="paper-testing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--conditions", default="C1,C2,C3,F200,FO200")
    p.add_argument("--jobs", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    conditions = tuple(c.strip() for c in args.conditions.split(","))
    figures = measure(args.preset, args.seed, args.draws, conditions, args.jobs)
    if args.json:
        print(json.dumps(figures, indent=1))
        return
    for key, by_cond in figures["effects"].items():
        for c, e in by_cond.items():
            print(f"{key:40} {c:6} {e['median']:+.1%} [{e['low']:+.1%}, {e['high']:+.1%}]")


if __name__ == "__main__":
    main()
