"""The simulated plant's calibration values and the paper's effects, as quoted in
docs/simulation.md.

    .venv/bin/python benchmarks/calibration.py [--seed 1]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from analysis.calibration import contact_growth, plant_contact_loop
from analysis.stability import critical_damping
from analysis.study import preset, simulate_study, summarize
from controller.sim.material import PRESETS
from controller.wire import PHASE


def targets(seed: int) -> dict[str, object]:
    out: dict[str, object] = {}
    for name in ("paper-testing", "paper-training"):
        result = simulate_study(preset(name, seed=seed), jobs=0)
        rows = []
        for trial, run in zip(result.plan.trials, result.runs, strict=True):
            rec = run.records
            truth, t, phase = rec["truth"], rec["t_s"], rec["phase"]
            target = np.flatnonzero(phase >= PHASE.TARGET)
            contact = (truth == 2) & (phase < PHASE.TARGET)
            rows.append(
                (
                    trial.condition,
                    t[-1],
                    rec["v_mps"][truth == 1].max(),
                    float(np.median(rec["f_h_n"][contact])),
                    t[target[0]] - run.onsets_s["contact"] if target.size else np.nan,
                )
            )

        def q(
            col: int, only: tuple[str, ...] | None = None, rows: list[tuple] = rows
        ) -> list[float]:
            vals = np.array([r[col] for r in rows if only is None or r[0] in only], dtype=float)
            return [round(float(v), 3) for v in np.nanpercentile(vals, [5, 50, 95])]

        conds = tuple(sorted({r[0] for r in rows} - {"T1"}))
        row: dict[str, object] = {
            "trials": len(rows),
            "trial_s_p5_p50_p95": q(1),
            "driving_peak_speed_mps_p5_p50_p95": q(2, conds),
            "f_h_contact_n_p5_p50_p95": q(3),
            "drill_5mm_s_p5_p50_p95": q(4),
            "summary": summarize(result)["conditions"],
        }
        if name == "paper-training":
            row["T1_peak_speed_mps_p5_p50_p95"] = q(2, ("T1",))
        out[name] = row
    return out


def stability() -> dict[str, object]:
    ply = PRESETS["plywood"]
    analysis = {
        f"alpha_{a}": critical_damping(plant_contact_loop(ply, alpha=a)).b_critical_nspm
        for a in (1.0, 0.85)
    }
    sim_ioac = {
        g.b_nspm: round(g.ratio, 2)
        for g in contact_growth(ply, [240, 250, 255, 260, 270, 280, 300])
    }
    sim_foac = {
        g.b_nspm: round(g.ratio, 2)
        for g in contact_growth(ply, [90, 100, 110, 120, 150], alpha=0.85)
    }
    return {
        "analysis_b_star": analysis,
        "simulation_growth_ioac": sim_ioac,
        "simulation_growth_foac_0.85": sim_foac,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    print(json.dumps({"stability": stability(), "targets": targets(args.seed)}, indent=1))


if __name__ == "__main__":
    main()
