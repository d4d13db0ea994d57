"""The simulated world's parameter tables and calibration figures, as docs/simulation.md
quotes them: generated from the code's own distributions and constants, never typed by hand.

    .venv/bin/python benchmarks/calibration.py --write-docs     # parameters + calibration
    .venv/bin/python benchmarks/calibration.py --parameters     # print the parameter tables
    .venv/bin/python benchmarks/calibration.py --json           # the figures as JSON

The parameter tables sit between `<!-- BEGIN generated: parameters -->` and its END marker
and tests/test_simulation_docs.py fails when they drift from the code; the calibration block
(`calibration`: whole studies, the Contact-stability analysis and simulation) is rewritten by
`--write-docs` (minutes); its analysis figures are checked by the same fast test.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from analysis.calibration import contact_growth, plant_contact_loop
from analysis.stability import critical_damping
from analysis.study import PRESETS as STUDIES
from analysis.study import WorldSpec, preset, simulate_study, summarize
from controller.sim import participant as P
from controller.sim import plant as plant_mod
from controller.sim.material import PRESETS, REFERENCE_RPM
from controller.trial import TrialSettings
from controller.wire import PHASE

DOC = Path(__file__).resolve().parents[1] / "docs" / "simulation.md"
STABILITY_B = {
    "cardboard": ([200, 240, 250, 260, 270, 280, 300], [90, 100, 110, 120, 150]),
    "plywood": ([380, 400, 410, 420, 440, 460], [170, 190, 200, 210, 230, 260]),
}


def _g(value: float) -> str:
    return f"{value:g}"


def _table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def parameter_tables() -> str:
    """Markdown of every world parameter, from the code (participant distributions, the
    hesitant population's differences, materials, plant constants, world options)."""
    out = []
    base = P.POPULATIONS["testing"]
    rows = [
        ["expected robot damping before trial 1 (feed-forward)"]
        + [
            ", ".join(
                f"{name}: uniform {_g(s.expected_damping_nspm[0])}-"
                f"{_g(s.expected_damping_nspm[1])} N s/m"
                for name, s in STUDIES.items()
            )
        ]
    ]
    for name, (label, unit) in P.POPULATION_FIELDS.items():
        rows.append([label, base[name].describe(unit)])
    out.append("Population `testing` (and `training`, drawn from other seeds):\n")
    out.append(_table(["parameter", "distribution"], rows))
    hes = P.POPULATIONS["hesitant"]
    diff = [
        [P.POPULATION_FIELDS[k][0], hes[k].describe(P.POPULATION_FIELDS[k][1])]
        for k in P.POPULATION_FIELDS
        if hes[k] != base[k]
    ]
    out.append("\nPopulation `hesitant` (`--population hesitant`) differs in:\n")
    out.append(_table(["parameter", "distribution"], diff))
    consts = [
        ["truth Driving onset: intentional handle force above", f"{_g(P.DRIVE_ONSET_N)} N"],
        ["co-contraction while pushing", f"+{_g(P.CO_CONTRACTION_NPM_PER_N)} N/m per N"],
        ["expected damping: trial-to-trial learning rate", _g(P.FF_LEARNING_RATE)],
        ["expected damping: within-movement rate", f"{_g(plant_mod.FF_ADAPT_PER_S)} /s"],
        [
            "... bounded to x the trial's start",
            f"{_g(plant_mod.FF_RANGE[0])}-{_g(plant_mod.FF_RANGE[1])}",
        ],
        ["voluntary position tracking", f"{_g(plant_mod.VOLUNTARY_POSITION_GAIN)} x c, 1/s"],
        ["final-approach creep", f"{_g(plant_mod.CREEP_MPS * 1e3)} mm/s"],
        ["contact felt", f"{_g(plant_mod.FEEL_N)} N"],
        ["thrust growth while drilling", f"{_g(plant_mod.PUSH_CREEP_NPS)} N/s"],
        [
            "motor-noise band / cutting-noise band",
            f"{_g(plant_mod.MOTOR_NOISE_HZ)} Hz / {_g(plant_mod.CUT_NOISE_HZ)} Hz",
        ],
    ]
    out.append("\nBehaviour constants (`controller/sim/participant.py`, `plant.py`):\n")
    out.append(_table(["constant", "value"], consts))
    mats = [
        [
            name,
            _g(m.k_e_npm),
            _g(m.b_e_nspm),
            _g(m.f_threshold_n),
            f"{m.kappa_mpns:.2g}",
            _g(m.push_factor),
            _g(m.cut_noise),
        ]
        for name, m in PRESETS.items()
    ]
    out.append(f"\nMaterials (`controller/sim/material.py`; kappa at {_g(REFERENCE_RPM)} rpm):\n")
    out.append(
        _table(
            [
                "preset",
                "k_e N/m",
                "b_e N s/m",
                "threshold N",
                "kappa m/(N s)",
                "push factor",
                "cut noise",
            ],
            mats,
        )
    )
    cfg = plant_mod.PlantConfig()
    parts = []
    for label, obj in (
        ("RobotModel", cfg.robot),
        ("SensorModel", cfg.sensors),
        ("DrillModel", cfg.drill),
    ):
        for f in fields(obj):
            parts.append(
                [
                    f"`{label}.{f.name}`",
                    _g(getattr(obj, f.name))
                    if not isinstance(getattr(obj, f.name), bool)
                    else str(getattr(obj, f.name)).lower(),
                ]
            )
    out.append("\nPlant (`controller/sim/plant.py`, defaults):\n")
    out.append(_table(["parameter", "default"], parts))
    world = WorldSpec()
    wrows = []
    for f in fields(world):
        value = getattr(world, f.name)
        wrows.append([f"`{f.name}`", str(value).lower() if isinstance(value, bool) else _g(value)])
    out.append(
        "\nWorld options (`phrilab simulate --world KEY=VALUE,...`, `analysis.study.WorldSpec`):\n"
    )
    out.append(_table(["key", "default"], wrows))
    ts = TrialSettings()
    depth = [
        [f"`TrialSettings.{name}`", _g(getattr(ts, name))]
        for name in (
            "target_depth_m",
            "depth_margin_m",
            "contact_force_n",
            "drill_kg",
            "contact_filter_hz",
            "compression_filter_hz",
            "stiffness_tolerance",
        )
    ]
    out.append("\nThe controller's depth (`controller/trial.py`, `controller/depth.py`):\n")
    out.append(_table(["setting", "default"], depth))
    return "\n".join(out) + "\n"


def stability_analysis() -> dict[str, dict[str, float]]:
    """b* by analysis for IOAC and FOAC 0.85 (m = 50) on each preset material."""
    out = {}
    for name, mat in PRESETS.items():
        out[name] = {
            f"alpha_{a}": round(
                critical_damping(plant_contact_loop(mat, alpha=a)).b_critical_nspm, 1
            )
            for a in (1.0, 0.85)
        }
    return out


def stability_simulation() -> dict[str, dict[str, dict[float, float]]]:
    """Growth of the contact oscillation by simulation (analysis.calibration.contact_growth)."""
    out = {}
    for name, (ioac_b, foac_b) in STABILITY_B.items():
        mat = PRESETS[name]
        out[name] = {
            "ioac": {
                g.b_nspm: round(g.ratio, 2) for g in contact_growth(mat, [float(b) for b in ioac_b])
            },
            "foac_0.85": {
                g.b_nspm: round(g.ratio, 2)
                for g in contact_growth(mat, [float(b) for b in foac_b], alpha=0.85)
            },
        }
    return out


def targets(seed: int) -> dict[str, Any]:
    """Plausibility targets and per-condition summaries of both full studies."""
    out: dict[str, Any] = {}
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
                    float(np.median(rec["f_h_n"][contact])) if contact.any() else np.nan,
                    t[target[0]] - run.onsets_s["contact"] if target.size else np.nan,
                    run.extra.get("hole_at_target_m", np.nan) * 1e3,
                )
            )

        def q(
            col: int, only: tuple[str, ...] | None = None, rows: list[tuple] = rows
        ) -> list[float]:
            vals = np.array([r[col] for r in rows if only is None or r[0] in only], dtype=float)
            return [round(float(v), 3) for v in np.nanpercentile(vals, [5, 50, 95])]

        conds = tuple(sorted({r[0] for r in rows} - {"T1"}))
        row: dict[str, Any] = {
            "trials": len(rows),
            "trial_s_p5_p50_p95": q(1),
            "driving_peak_speed_mps_p5_p50_p95": q(2, conds),
            "f_h_contact_n_p5_p50_p95": q(3),
            "drill_5mm_s_p5_p50_p95": q(4),
            "hole_at_retract_mm_p5_p50_p95": q(5),
            "summary": summarize(result)["conditions"],
        }
        if name == "paper-training":
            row["T1_peak_speed_mps_p5_p50_p95"] = q(2, ("T1",))
        out[name] = row
    return out


def _trio(v: list[float], scale: float = 1.0, digits: int = 3) -> str:
    return " / ".join(f"{x * scale:.{digits}g}" for x in v)


def calibration_markdown(seed: int) -> tuple[str, dict[str, Any]]:
    tg = targets(seed)
    ana = stability_analysis()
    sim = stability_simulation()
    te, tr = tg["paper-testing"], tg["paper-training"]
    out = [f"Measured by `benchmarks/calibration.py --write-docs` (seed {seed}, full studies).\n"]
    out.append(
        _table(
            ["target", "testing study (cardboard, C1-C3)", "training study (plywood, T1-T3)"],
            [
                [
                    "trial lasts 8-25 s",
                    _trio(te["trial_s_p5_p50_p95"]) + " s",
                    _trio(tr["trial_s_p5_p50_p95"]) + " s",
                ],
                [
                    "Driving peak speed 0.05-0.25 m/s",
                    _trio(te["driving_peak_speed_mps_p5_p50_p95"]) + " m/s",
                    _trio(tr["driving_peak_speed_mps_p5_p50_p95"])
                    + " (T2, T3); T1 "
                    + _trio(tr["T1_peak_speed_mps_p5_p50_p95"]),
                ],
                [
                    "F_h during Contact 10-60 N",
                    _trio(te["f_h_contact_n_p5_p50_p95"]) + " N",
                    _trio(tr["f_h_contact_n_p5_p50_p95"]) + " N",
                ],
                [
                    "5 mm drilled in 1-6 s",
                    _trio(te["drill_5mm_s_p5_p50_p95"]) + " s",
                    _trio(tr["drill_5mm_s_p5_p50_p95"]) + " s",
                ],
                [
                    "hole at RETRACT (target 5 mm)",
                    _trio(te["hole_at_retract_mm_p5_p50_p95"]) + " mm",
                    _trio(tr["hole_at_retract_mm_p5_p50_p95"]) + " mm",
                ],
            ],
        )
    )
    out.append("\n(p5 / median / p95 over trials.)\n")
    out.append("\nContact threshold b* by analysis (m = 50, the nominal pushing arm):\n")
    out.append(
        _table(
            ["material", "IOAC b* (N s/m)", "FOAC 0.85 b* (N s/m)"],
            [[m, _g(v["alpha_1.0"]), _g(v["alpha_0.85"])] for m, v in ana.items()],
        )
    )
    out.append(
        "\nBy simulation (growth of the contact oscillation 6-8 s vs 2-4 s after contact;"
        " > 1 grows):\n"
    )
    for mat, rows in sim.items():
        for ctrl, growth in rows.items():
            out.append(f"\n{mat}, {ctrl.replace('_', ' ')}:\n")
            out.append(
                _table(
                    ["b"] + [_g(b) for b in growth], [["growth"] + [_g(g) for g in growth.values()]]
                )
            )
    summ = te["summary"]
    c1 = summ["C1"]
    eff = []
    for c, row in summ.items():
        e, a = row["effort_driving_j"], row["peak_osc_amplitude_contact_mps"]
        eff.append(
            [
                c,
                f"{e:.3g}",
                f"{row['mean_f_h_driving_n']:.3g}",
                f"{row['mean_v_driving_mps']:.3g}",
                f"{a * 1e3:.3g}",
                f"{(e / c1['effort_driving_j'] - 1) * 100:+.0f} %",
                f"{(a / c1['peak_osc_amplitude_contact_mps'] - 1) * 100:+.0f} %",
                f"{row['max_depth_mm']:.3g}",
            ]
        )
    out.append(f"\nThe testing study's effects (oracle labels, seed {seed}, participant means):\n")
    out.append(
        _table(
            [
                "condition",
                "E_h Driving J",
                "F_h Driving N",
                "v Driving m/s",
                "A_osc Contact mm/s",
                "E_h vs C1",
                "A_osc vs C1",
                "max hole mm",
            ],
            eff,
        )
    )
    figures = {"targets": tg, "stability_analysis": ana, "stability_simulation": sim}
    return "\n".join(out) + "\n", figures


def replace_block(text: str, name: str, body: str) -> str:
    """Text with the block between the BEGIN/END markers of `name` replaced by body."""
    begin, end = f"<!-- BEGIN generated: {name} -->", f"<!-- END generated: {name} -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ValueError(f"docs/simulation.md has no {name} markers")
    return pattern.sub(lambda _: f"{begin}\n{body}{end}", text)


def block(text: str, name: str) -> str:
    begin, end = f"<!-- BEGIN generated: {name} -->\n", f"<!-- END generated: {name} -->"
    start = text.index(begin) + len(begin)
    return text[start : text.index(end, start)]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--parameters", action="store_true", help="print the parameter tables")
    p.add_argument("--write-docs", action="store_true", help="rewrite docs/simulation.md's blocks")
    p.add_argument("--json", action="store_true", help="print the calibration figures as JSON")
    args = p.parse_args()
    if args.parameters:
        print(parameter_tables(), end="")
        return
    text = DOC.read_text(encoding="utf-8")
    text = replace_block(text, "parameters", parameter_tables())
    body, figures = calibration_markdown(args.seed)
    if args.write_docs:
        DOC.write_text(replace_block(text, "calibration", body), encoding="utf-8")
    if args.json or not args.write_docs:
        print(
            json.dumps(
                figures,
                indent=1,
                default=lambda o: None if isinstance(o, float) and math.isnan(o) else o,
            )
        )


if __name__ == "__main__":
    main()
