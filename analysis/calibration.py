"""How the simulated plant compares with the paper: its Contact-phase stability threshold by
analysis (on the plant's own parameters) and by simulation, and the calibration targets.

    phrilab stability --plant cardboard --alpha 1 --json
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from analysis.stability import ContactLoop
from controller.conditions import parse_condition
from controller.loop import LoopConfig
from controller.sim.material import Material
from controller.sim.participant import FAST, Participant, draw_trial, pushing_arm
from controller.sim.plant import DrillModel, PlantConfig, RobotModel, Scene, SensorModel
from controller.sim.runner import run_trials
from controller.sources import OracleSource
from controller.trial import TrialSettings


def plant_contact_loop(
    material: Material,
    m: float = 50.0,
    alpha: float = 1.0,
    participant: Participant = FAST,
    robot: RobotModel | None = None,
    rate_hz: float = 500.0,
) -> ContactLoop:
    """The linear Contact loop of the simulated plant, for analysis.stability.

    G(s): the robot's lag and delay, plus half a cycle for the loop's zero-order hold.
    Z_h: the pushing arm (co-contraction at the participant's thrust on this material), with
    the drill body's mass (the interaction sensor sees it accelerate).
    Z_env: the material's contact damping and stiffness.
    """
    rob = robot or RobotModel()
    m_h, b_h, k_h = pushing_arm(participant, participant.push_n * material.push_factor)
    return ContactLoop(
        m_kg=m,
        alpha=alpha,
        robot_bandwidth_rad_s=rob.bandwidth_rad_s,
        robot_delay_s=rob.delay_s + 0.5 / rate_hz,
        human=(m_h + rob.drill_kg, b_h, k_h),
        env=(material.b_e_nspm, material.k_e_npm),
    )


@dataclass(frozen=True)
class Growth:
    """Oscillation of v during a long Contact phase with fixed damping b: the peak deviation
    from the mean 2-4 s after contact and 6-8 s after contact; ratio > 1 means it grows."""

    b_nspm: float
    early_mps: float
    late_mps: float

    @property
    def ratio(self) -> float:
        return self.late_mps / self.early_mps if self.early_mps > 0 else float("inf")

    @property
    def stable(self) -> bool:
        return self.ratio < 1.0


def contact_growth(
    material: Material,
    dampings: list[float],
    alpha: float = 1.0,
    m: float = 50.0,
    rate_hz: float = 500.0,
) -> list[Growth]:
    """Simulate one long Contact phase per damping (noise-free plant, fast participant, a
    material that does not cut) and measure whether the contact oscillation grows."""
    quiet_material = replace(material, kappa_mpns=1e-12, cut_noise=0.0)
    person = replace(FAST, tremor_n=0.0, motor_noise=0.0)
    intent = draw_trial(person, np.random.default_rng(3))
    plant = PlantConfig(
        rate_hz=rate_hz,
        sensors=SensorModel(
            noise_n=0.0,
            tare_residue_sd_n=0.0,
            drift_sd_nps=0.0,
            quantum_n=1e-9,
            handle_vibration=0.0,
        ),
        drill=DrillModel(0.0, 0.0),
    )
    controller = "foac" if alpha < 1.0 else "ioac"
    conds = [
        parse_condition(
            {"name": f"b{b:g}", "controller": controller, "m": m, "b": b, "alpha": alpha}
        )
        for b in dampings
    ]
    scenes = [Scene(person, intent, quiet_material, 2000.0, 0.2, seed=5) for _ in dampings]
    loop = LoopConfig(rate_hz=rate_hz, trial=TrialSettings(timeout_s=14.0, target_depth_m=0.04))
    runs = run_trials(scenes, conds, lambda b, r: OracleSource(b), loop, plant)
    out = []
    r = int(rate_hz)
    for b, run in zip(dampings, runs, strict=True):
        n = int(round(run.onsets_s["contact"] * rate_hz))
        v = run.records["v_mps"]
        early, late = v[n + 2 * r : n + 4 * r], v[n + 6 * r : n + 8 * r]
        out.append(
            Growth(
                b,
                float(np.abs(early - early.mean()).max()),
                float(np.abs(late - late.mean()).max()),
            )
        )
    return out
