"""How free are the simulated world's cues? The audit's three-threshold rule against the
ground truth of a testing study, and the oracle-label effects (C2/C3 vs C1), per condition.

    .venv/bin/python benchmarks/cues.py --seeds 1,2 --json
    PYTHONPATH=/path/to/other/checkout .venv/bin/python benchmarks/cues.py   # another world

The rule (docs/reviews, issue 12): Contact if the 30 ms mean of F_h - F_int > 2 N; Driving if
the 30 ms mean of |F_h| > 0.6 N or the 120 ms standard deviation of F_h > 0.1 N; else Idle
(trailing windows, causal). Its accuracy is the share of samples where it equals the truth,
over the classifier's evaluation span (docs/classifier.md: from the start to RETRACT, the
first sample whose phase is TARGET).
It uses only `analysis.study.preset/simulate_study/summarize`, so the same script measures
an older checkout's world.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from analysis.study import preset, simulate_study, summarize
from controller.wire import PHASE

RATE_HZ = 500.0


def _trailing_mean(x: np.ndarray, n: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, x.size + 1)
    lo = np.maximum(i - n, 0)
    return (c[i] - c[lo]) / (i - lo)


def rule_labels(f_h: np.ndarray, f_int: np.ndarray, rate_hz: float = RATE_HZ) -> np.ndarray:
    """The audit's three-threshold rule, sample by sample (0 Idle, 1 Driving, 2 Contact)."""
    n30, n120 = int(round(0.03 * rate_hz)), int(round(0.12 * rate_hz))
    sep = _trailing_mean(f_h - f_int, n30)
    grip = _trailing_mean(np.abs(f_h), n30)
    mean = _trailing_mean(f_h, n120)
    var = np.maximum(_trailing_mean(f_h * f_h, n120) - mean * mean, 0.0)
    driving = (grip > 0.6) | (np.sqrt(var) > 0.1)
    return np.where(sep > 2.0, 2, np.where(driving, 1, 0))


def rule_accuracy(result: Any) -> dict[str, dict[str, float]]:
    """Per condition: sample accuracy and per-class recall of the rule against the truth."""
    hits: dict[str, np.ndarray] = {}
    for trial, run in zip(result.plan.trials, result.runs, strict=True):
        rec = run.records
        stop = np.flatnonzero(rec["phase"] >= PHASE.TARGET)
        rec = rec[: stop[0]] if stop.size else rec
        truth = rec["truth"].astype(int)
        pred = rule_labels(rec["f_h_n"].astype(float), rec["f_int_n"].astype(float))
        conf = hits.setdefault(trial.condition, np.zeros((3, 3)))
        np.add.at(conf, (truth, pred), 1)
    out = {}
    for cond, conf in hits.items():
        recall = np.diag(conf) / np.maximum(conf.sum(axis=1), 1)
        out[cond] = {
            "accuracy": round(float(np.trace(conf) / conf.sum()) * 100, 2),
            "recall_idle": round(float(recall[0]) * 100, 2),
            "recall_driving": round(float(recall[1]) * 100, 2),
            "recall_contact": round(float(recall[2]) * 100, 2),
        }
    return out


def effects(result: Any) -> dict[str, Any]:
    """Mean effort and oscillation per condition and their change against C1 (%)."""
    summ = summarize(result)["conditions"]
    c1 = summ["C1"]
    out: dict[str, Any] = {}
    for cond, row in summ.items():
        e, a = row["effort_driving_j"], row["peak_osc_amplitude_contact_mps"]
        out[cond] = {
            "effort_driving_j": e,
            "peak_osc_amplitude_contact_mps": a,
            "n": row["n"],
            "effort_vs_c1_pct": round((e / c1["effort_driving_j"] - 1) * 100, 1),
            "osc_vs_c1_pct": round((a / c1["peak_osc_amplitude_contact_mps"] - 1) * 100, 1),
        }
    return out


def measure(seeds: list[int], participants: int | None, jobs: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for seed in seeds:
        result = simulate_study(preset("paper-testing", seed=seed, participants=participants), jobs)
        out[f"seed_{seed}"] = {"rule": rule_accuracy(result), "effects": effects(result)}
    return out


def markdown(figures: dict[str, Any]) -> str:
    head = "| seed | condition | rule accuracy % | Driving recall % | E_h vs C1 | A_osc vs C1 | n |"
    lines = [head]
    lines.append("|---|---|---|---|---|---|---|")
    for seed, row in figures.items():
        for cond, rule in row["rule"].items():
            eff = row["effects"][cond]
            lines.append(
                f"| {seed.removeprefix('seed_')} | {cond} | {rule['accuracy']:.1f} | "
                f"{rule['recall_driving']:.1f} | {eff['effort_vs_c1_pct']:+.0f} % | "
                f"{eff['osc_vs_c1_pct']:+.0f} % | {eff['n']} |"
            )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", default="1,2", help="testing-study seeds, comma-separated")
    p.add_argument("--participants", type=int, help="participants per study (the preset's 12)")
    p.add_argument("--jobs", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    figures = measure([int(s) for s in args.seeds.split(",")], args.participants, args.jobs)
    print(json.dumps(figures, indent=1) if args.json else markdown(figures))


if __name__ == "__main__":
    main()
