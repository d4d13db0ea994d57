"""Simulated participants: parameter sets drawn from seeded distributions.

A participant has an arm impedance Z_h = m_h s + b_h + k_h / s (relaxed; stiffer while pushing,
by co-contraction) and habits: how fast they react to START, whether they rest a hand on the
handle before driving, how long and how fast they approach the workpiece, whether they hesitate
before contact, how hard they push, how fast they react to RETRACT, and how late they see
their own motion (visuomotor delay). `draw_participant(rng)` draws one from a population's
distributions (`POPULATIONS`, tabulated in docs/simulation.md from this very table);
`draw_trial(participant, rng)` adds the trial-to-trial variation of one attempt, and
`expected_damping` the trial-to-trial adaptation of what they expect of the robot.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from controller.errors import InputError


@dataclass(frozen=True)
class Dist:
    """One parameter's population distribution: uniform(lo, hi), or lognormal(median, sigma)
    clipped to [lo, hi] when given."""

    kind: str  # "uniform" or "lognormal"
    a: float  # lo (uniform) or median (lognormal)
    b: float  # hi (uniform) or sigma (lognormal)
    lo: float = -math.inf  # clip (lognormal only)
    hi: float = math.inf

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        value = float(self.a * np.exp(self.b * rng.standard_normal()))
        return float(np.clip(value, self.lo, self.hi))

    def describe(self, unit: str = "") -> str:
        """For the docs' table: 'uniform 0.5-1.2 s', 'lognormal, median 2 kg, sigma 0.2'."""
        u = f" {unit}" if unit else ""
        if self.kind == "uniform":
            return f"uniform {self.a:g}-{self.b:g}{u}"
        text = f"lognormal, median {self.a:g}{u}, sigma {self.b:g}"
        if math.isfinite(self.lo) or math.isfinite(self.hi):
            text += f", clipped {self.lo:g}-{self.hi:g}{u}"
        return text


def _lognormal(rng: np.random.Generator, median: float, sigma: float) -> float:
    return float(median * np.exp(sigma * rng.standard_normal()))


@dataclass(frozen=True)
class Participant:
    """One simulated person (units in names)."""

    code: str
    m_h_kg: float  # arm mass
    b_h_nspm: float  # arm damping (relaxed)
    k_h_npm: float  # arm stiffness (relaxed)
    ff_nspm: float  # feed-forward: the damping the person expects of the robot at the start
    ff_kg: float  # feed-forward: the inertia the person expects of the robot
    track_nspm: float  # voluntary, visually guided velocity tracking while moving
    react_start_s: float  # START -> starts reaching
    reach_s: float  # hand travel to the handle
    slow_grasp_p: float  # probability of a slow, noisy grasp
    approach_s: float  # typical approach duration (minimum jerk)
    hesitate_p: float  # probability of stopping just before contact
    push_n: float  # typical drilling thrust on plywood
    react_retract_s: float  # RETRACT -> starts pulling out
    tremor_n: float  # physiological tremor amplitude
    tremor_hz: float
    motor_noise: float  # signal-dependent force noise while pushing (fraction of the force)
    rest_p: float = 0.0  # probability of resting the hand on the handle before driving
    rest_n: float = 0.0  # force of a hand resting on the handle
    visuomotor_delay_s: float = 0.0  # delay of the voluntary correction (seen motion)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Participant:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in names})


EXPECTED_DAMPING_NSPM = (120.0, 280.0)
"""Range of the damping people expect of the robot before their first trial (testing
population: a short familiarisation on the testing study's controllers, b 200-400, that
left them expecting a light robot). From then on they adapt (`expected_damping`)."""

FF_LEARNING_RATE = 0.3
"""Fraction of the gap between the expected and the felt Driving damping that a person
closes per trial (trial-to-trial motor adaptation to a new dynamics; see docs/simulation.md)."""

DRIVE_ONSET_N = 2.0
"""Truth Driving begins the first time the person's intentional force on the handle exceeds
this (the paper labels Driving from the first F_h above "some threshold")."""

CO_CONTRACTION_NPM_PER_N = 25.0
"""Arm endpoint stiffness added per newton of intended thrust while pushing (co-contraction:
stiffness grows about linearly with the force a person exerts)."""

POPULATION_FIELDS: dict[str, tuple[str, str]] = {
    "m_h_kg": ("arm mass m_h", "kg"),
    "b_h_nspm": ("arm damping b_h (relaxed)", "N s/m"),
    "k_h_npm": ("arm stiffness k_h (relaxed)", "N/m"),
    "ff_kg": ("expected robot inertia", "kg"),
    "track_nspm": ("voluntary speed tracking c", "N s/m"),
    "visuomotor_delay_s": ("visuomotor delay of the voluntary correction", "s"),
    "react_start_s": ("START reaction", "s"),
    "reach_s": ("reach to the handle", "s"),
    "rest_p": ("probability of resting the hand on the handle first", ""),
    "rest_n": ("resting force on the handle", "N"),
    "slow_grasp_p": ("slow-grasp probability", ""),
    "approach_s": ("approach duration", "s"),
    "hesitate_p": ("hesitation probability", ""),
    "push_n": ("push force (plywood; x material push factor)", "N"),
    "react_retract_s": ("RETRACT reaction", "s"),
    "tremor_n": ("tremor amplitude", "N"),
    "tremor_hz": ("tremor frequency", "Hz"),
    "motor_noise": ("motor noise while pushing (fraction of the thrust)", ""),
}
"""The drawn parameters in draw order, with the docs' names and units."""

_BASE: dict[str, Dist] = {
    "m_h_kg": Dist("lognormal", 2.0, 0.2),
    "b_h_nspm": Dist("lognormal", 20.0, 0.25),
    "k_h_npm": Dist("lognormal", 300.0, 0.25),
    "ff_kg": Dist("uniform", 25.0, 55.0),
    "track_nspm": Dist("uniform", 80.0, 200.0),
    "visuomotor_delay_s": Dist("uniform", 0.10, 0.20),
    "react_start_s": Dist("uniform", 0.5, 1.2),
    "reach_s": Dist("uniform", 0.6, 1.3),
    "rest_p": Dist("uniform", 0.2, 0.7),
    "rest_n": Dist("uniform", 0.2, 1.0),
    "slow_grasp_p": Dist("uniform", 0.1, 0.5),
    "approach_s": Dist("lognormal", 3.2, 0.2),
    "hesitate_p": Dist("uniform", 0.4, 0.9),
    "push_n": Dist("lognormal", 30.0, 0.15, 20.0, 42.0),
    "react_retract_s": Dist("lognormal", 0.35, 0.25, 0.18, 0.8),
    "tremor_n": Dist("uniform", 0.2, 0.7),
    "tremor_hz": Dist("uniform", 8.0, 12.0),
    "motor_noise": Dist("uniform", 0.04, 0.08),
}

POPULATIONS: dict[str, dict[str, Dist]] = {
    "testing": _BASE,
    "training": _BASE,
    # A shifted population for robustness tests: slow to start, often resting a hand on the
    # handle first, slow and noisy grasps, slow approaches, nearly always hesitating.
    "hesitant": {
        **_BASE,
        "react_start_s": Dist("uniform", 1.0, 2.0),
        "rest_p": Dist("uniform", 0.7, 1.0),
        "slow_grasp_p": Dist("uniform", 0.5, 0.9),
        "approach_s": Dist("lognormal", 5.0, 0.2),
        "hesitate_p": Dist("uniform", 0.85, 1.0),
        "track_nspm": Dist("uniform", 60.0, 140.0),
    },
}
"""Population distributions by name (testing and training share them; they differ in their
seeds and in the expected damping the study gives them)."""


def check_population(name: str) -> None:
    if name not in POPULATIONS:
        raise InputError(f"unknown population {name!r} (populations: {', '.join(POPULATIONS)})")


def draw_participant(
    rng: np.random.Generator,
    code: str,
    expected_damping_nspm: tuple[float, float] = EXPECTED_DAMPING_NSPM,
    population: str = "testing",
) -> Participant:
    """A participant from the population's distributions (see docs/simulation.md)."""
    check_population(population)
    dists = POPULATIONS[population]
    ff = float(rng.uniform(*expected_damping_nspm))
    values = {name: dists[name].draw(rng) for name in POPULATION_FIELDS}
    return Participant(code=code, ff_nspm=ff, **values)


FAST = Participant(
    code="fast",
    m_h_kg=2.0,
    b_h_nspm=20.0,
    k_h_npm=300.0,
    ff_nspm=220.0,
    ff_kg=45.0,
    track_nspm=150.0,
    react_start_s=0.2,
    reach_s=0.3,
    slow_grasp_p=0.0,
    approach_s=1.2,
    hesitate_p=0.0,
    push_n=30.0,
    react_retract_s=0.2,
    tremor_n=0.3,
    tremor_hz=10.0,
    motor_noise=0.03,
    rest_p=0.0,
    rest_n=0.5,
    visuomotor_delay_s=0.15,
)
"""A quick, decisive participant for short tests (a trial lasts about 5 s on plywood), with
the population's median arm (the Contact stability analysis uses it as the nominal arm)."""


def pushing_arm(p: Participant, push_n: float) -> tuple[float, float, float]:
    """(m_h kg, b_h N s/m, k_h N/m) of the arm while pushing with thrust push_n (N): stiffness
    raised by co-contraction, damping at the relaxed arm's damping ratio (b ~ sqrt(k))."""
    k = p.k_h_npm + CO_CONTRACTION_NPM_PER_N * max(push_n, 0.0)
    return p.m_h_kg, p.b_h_nspm * math.sqrt(k / p.k_h_npm), k


@dataclass(frozen=True)
class TrialIntent:
    """What one participant intends in one attempt (drawn per trial)."""

    react_start_s: float
    reach_s: float
    grasp_s: float
    grasp_noise_n: float  # 0 for a clean grasp
    approach_s: float
    gap_m: float  # where the approach slows down, short of the surface
    pause_s: float  # how long the person stops there (long when hesitating)
    final_s: float  # final approach duration
    press_m: float  # how far beyond the surface the final approach aims
    push_n: float
    push_rise_s: float
    react_retract_s: float
    retract_m: float
    retract_s: float
    tremor_phase: float
    rest_s: float = 0.0  # hand resting on the handle before driving
    ff_nspm: float = 0.0  # the damping expected of the robot in this attempt

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def draw_trial(p: Participant, rng: np.random.Generator) -> TrialIntent:
    """One attempt's intent: the participant's habits with trial-to-trial variation. The
    expected damping is the participant's own (`expected_damping` adapts it over a study)."""
    slow = rng.random() < p.slow_grasp_p
    hesitate = rng.random() < p.hesitate_p
    intent = TrialIntent(
        react_start_s=p.react_start_s * _lognormal(rng, 1.0, 0.15),
        reach_s=p.reach_s * _lognormal(rng, 1.0, 0.15),
        grasp_s=float(rng.uniform(0.5, 1.4) if slow else rng.uniform(0.1, 0.3)),
        grasp_noise_n=float(rng.uniform(0.8, 2.0) if slow else 0.0),
        approach_s=p.approach_s * _lognormal(rng, 1.0, 0.12),
        gap_m=float(rng.uniform(0.008, 0.025)),
        pause_s=float(rng.uniform(0.2, 1.0) if hesitate else rng.uniform(0.0, 0.08)),
        final_s=float(rng.uniform(0.9, 1.6)),
        press_m=float(rng.uniform(-0.002, 0.001)),
        push_n=p.push_n * _lognormal(rng, 1.0, 0.12),
        push_rise_s=float(rng.uniform(0.25, 0.6)),
        react_retract_s=p.react_retract_s * _lognormal(rng, 1.0, 0.15),
        retract_m=float(rng.uniform(0.03, 0.06)),
        retract_s=float(rng.uniform(0.7, 1.3)),
        tremor_phase=float(rng.uniform(0.0, 2 * np.pi)),
    )
    # Drawn after the older fields so that a participant's other habits keep their streams.
    rests = rng.random() < p.rest_p
    rest = float(rng.uniform(0.3, 1.5) if rests else rng.uniform(0.0, 0.1))
    return replace(intent, rest_s=rest, ff_nspm=p.ff_nspm)


def expected_damping(
    prior_nspm: float, felt_nspm: Sequence[float], rate: float = FF_LEARNING_RATE
) -> list[float]:
    """The damping a person expects at each of their trials (N s/m), in their order: an
    exponential average of the Driving damping felt in the earlier trials,
    e_1 = prior, e_{k+1} = e_k + rate (felt_k - e_k)."""
    if not (math.isfinite(rate) and 0.0 <= rate <= 1.0):
        raise InputError(f"ff_learning_rate must be 0-1, got {rate!r}")
    out, e = [], float(prior_nspm)
    for felt in felt_nspm:
        out.append(e)
        e += rate * (float(felt) - e)
    return out
