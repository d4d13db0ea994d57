"""Depth from physics (controller/depth.py, controller/trial.py, the safety layer's depth
limit), checked against the simulated plant's hole (an independent oracle: the plant's
cutting model, which the controller never sees), with good and deliberately bad classifiers."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from controller.conditions import library, parse_condition
from controller.loop import LoopConfig
from controller.sim.material import PRESETS, Material
from controller.sim.participant import FAST, draw_trial
from controller.sim.plant import PlantConfig, Scene
from controller.sim.runner import TrialRun, run_trials
from controller.sources import Observation, OracleSource, SubtaskSource
from controller.subtask import CONTACT, DRIVING
from controller.trial import TrialSettings
from controller.wire import PHASE, SafetyFlag

RATE = 500.0
TARGET = 0.005
MARGIN = 0.001


class Constant(SubtaskSource):
    """A classifier that is always wrong the same way: `label` once the trial starts."""

    name = "constant"

    def __init__(self, batch: int, label: int) -> None:
        super().__init__(batch)
        self.label = label

    def update(self, obs: Observation) -> None:
        self.raw[:] = self.label
        self.probs[:] = 0.0
        self.probs[:, self.label] = 1.0


SOFT = replace(PRESETS["cardboard"], name="soft", k_e_npm=5000.0)
STIFF = replace(PRESETS["plywood"], name="stiff", k_e_npm=20000.0)
# Fixed IOAC b 600: stable in Contact on all three (the stiff one is unstable at C1-C3's 400).
STABLE = parse_condition({"name": "b600", "controller": "ioac", "m": 50, "b": 600, "alpha": 1.0})


def _scenes(
    material: Material, registered: bool, stiffness_error: float | None, seeds: tuple[int, ...]
) -> list[Scene]:
    scenes = []
    for seed in seeds:
        intent = draw_trial(FAST, np.random.default_rng(seed))
        k_reg = np.nan if stiffness_error is None else material.k_e_npm * (1 + stiffness_error)
        scenes.append(
            Scene(
                FAST,
                intent,
                material,
                4500.0,
                0.15,
                seed=seed,
                surface_registered=registered,
                stiffness_npm=k_reg,
            )
        )
    return scenes


# Each case: (material, surface registered, registered stiffness error or None for none).
GOOD_CASES: dict[str, tuple[Material, bool, float | None]] = {
    "card": (PRESETS["cardboard"], True, 0.0),
    "card-detect": (PRESETS["cardboard"], False, 0.0),  # surface found by the contact force
    "card+10%": (PRESETS["cardboard"], True, 0.1),  # registered 10 % too stiff
    "card-10%": (PRESETS["cardboard"], True, -0.1),  # ... 10 % too soft
    "soft": (SOFT, True, 0.0),
    "stiff-detect": (STIFF, False, 0.0),
    "soft-unregistered": (SOFT, True, None),
}
BAD_CASES: dict[str, tuple[Material, bool, float | None]] = {
    f"{material.name}-{'registered' if registered else 'detect'}": (material, registered, 0.1)
    for material in (PRESETS["cardboard"], STIFF, SOFT)
    for registered in (True, False)
}


@functools.cache
def _runs(source: str) -> dict[str, list[TrialRun]]:
    """Every case of `source` in one batched simulation (the runner's rows are independent,
    so a batch gives each trial what it would get alone), two seeds per case."""
    cases = GOOD_CASES if source == "oracle" else BAD_CASES
    seeds = (1, 2)
    scenes = [s for case in cases.values() for s in _scenes(*case, seeds)]
    factories = {
        "oracle": lambda b, r: OracleSource(b),
        "never-contact": lambda b, r: Constant(b, DRIVING),
        "always-contact": lambda b, r: Constant(b, CONTACT),
    }
    settings = TrialSettings(target_depth_m=TARGET, depth_margin_m=MARGIN, timeout_s=25.0)
    runs = run_trials(
        scenes,
        [STABLE] * len(scenes),
        factories[source],
        LoopConfig(rate_hz=RATE, trial=settings),
        PlantConfig(rate_hz=RATE),
    )
    n = len(seeds)
    return {name: runs[i * n : (i + 1) * n] for i, name in enumerate(cases)}


@pytest.mark.parametrize("case", [c for c in GOOD_CASES if c != "soft-unregistered"])
def test_retract_follows_the_hole(case: str) -> None:
    """With a good classifier RETRACT shows when the hole, not the elastic press, reaches
    the target: within the registration error's share of the compression (plus the
    filter's lag), on soft and stiff workpieces."""
    material, _, error = GOOD_CASES[case]
    assert error is not None
    for run in _runs("oracle")[case]:
        assert run.outcome == "done"
        hole = run.extra["hole_at_target_m"]
        press = 30.0 * material.push_factor / material.k_e_npm  # about the thrust's compression
        assert abs(hole - TARGET) < 0.0005 + abs(error) * press, (material.name, hole)


def test_an_unregistered_workpiece_is_drilled_short_never_deep() -> None:
    """Without a registered stiffness the depth is the tip's: RETRACT comes early."""
    for run in _runs("oracle")["soft-unregistered"]:
        assert run.outcome == "done"
        assert 0.0005 < run.extra["hole_at_target_m"] < TARGET - 0.002  # soft: mm of press


@pytest.mark.parametrize("case", list(BAD_CASES))
@pytest.mark.parametrize("source", ["never-contact", "always-contact"])
def test_a_bad_classifier_never_drills_past_the_limit(source: str, case: str) -> None:
    """Issue 14's phantom surface: the classifier's verdict sets no surface and cannot carry
    the hole past target + margin; RETRACT shows and the safety flag is raised."""
    for run in _runs(source)[case]:
        rec = run.records
        assert run.hole_depth_m <= TARGET + MARGIN, (source, run.hole_depth_m)
        assert run.hole_depth_m > TARGET - 0.001  # it did drill: the limit, not a stall
        assert np.any(rec["phase"] == PHASE.TARGET)
        if source == "never-contact":  # no Contact phase at all: the limit shows RETRACT
            assert np.any(rec["safety_flags"] & SafetyFlag.DEPTH_LIMIT)
            assert not np.any(rec["phase"] == PHASE.CONTACT)
        assert run.outcome == "done"


def test_the_depth_estimate_tracks_the_hole_while_drilling() -> None:
    """Sample by sample in Contact, the registered-stiffness estimate follows the plant's
    hole (the oracle) to a fraction of a millimetre; the tip's depth does not."""
    from controller.loop import ControlLoop
    from controller.sim.plant import Plant

    mat = PRESETS["cardboard"]
    scene = Scene(FAST, draw_trial(FAST, np.random.default_rng(3)), mat, 4500.0, 0.15, seed=3)
    plant = Plant([scene], PlantConfig(rate_hz=RATE))
    loop = ControlLoop(LoopConfig(rate_hz=RATE), [library()["C1"]], OracleSource(1))
    loop.start_trials(
        np.arange(1),
        plant.x.copy(),
        plant.surface_m.copy(),
        homed=True,
        stiffness_npm=np.array([mat.k_e_npm]),
    )
    est, hole, tip = [], [], []
    for step in range(8000):
        m = plant.measure()
        obs = Observation(
            np.array([step / RATE]), m["x_m"], m["v_mps"], m["f_int_n"], m["f_h_n"], m["truth"]
        )
        v = loop.step(obs)
        if loop.phase[0] == PHASE.CONTACT and plant.hole_m[0] > 0.001:
            est.append(float(loop.depth[0]))
            hole.append(float(plant.hole_m[0]))
            tip.append(float(plant.tip_m()[0]))
        if loop.phase[0] >= PHASE.TARGET:
            break
        plant.advance(v, loop.phase)
    err = np.abs(np.array(est) - np.array(hole))
    assert len(est) > 200
    assert np.median(err) < 0.0002 and err.max() < 0.0006
    assert np.median(np.array(tip) - np.array(hole)) > 0.001  # the elastic press is mm
