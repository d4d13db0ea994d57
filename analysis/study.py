"""Whole simulated studies: participants x conditions x repetitions, batched.

    phrilab simulate --preset paper-testing --seed 1 --out studies/testing
    phrilab simulate --preset paper-training --seed 1 --out studies/training

A study is specified by a `StudySpec` (a preset with overrides). Every participant performs
every condition `reps` times in one seeded order shared by all participants (as in the
paper). All trials run at once through the controller's loop code (`runner.run_trials`),
split over worker processes; each trial's randomness comes from its own seed, so the results
are bit-for-bit those of running each trial alone. A paired study (`paired`) keys that seed
by participant and repetition instead of position, so every condition meets the same intents
and noise (common random numbers); `simulate_draws` runs independent draws of a study and
summarises its effects over them.

Summaries are the paper's statistics (analysis.analyze.study_statistics on the trial table of
analysis.trials): participant means per condition, then the population mean with its 95 % t
interval; every excluded trial is listed with its reason.

The output folder holds `study.json` (the manifest) and `trials/*.phtrial`; it is written to
a temporary sibling folder and renamed into place at the end, so a failed run leaves nothing.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller import __version__
from controller.admittance import check_rate
from controller.conditions import Condition, resolve
from controller.drivers.sim import FAST_PARTICIPANT, PARTICIPANTS, POPULATION
from controller.errors import InputError
from controller.loop import LoopConfig
from controller.sim.material import Material, load_material
from controller.sim.participant import (
    FAST,
    FF_LEARNING_RATE,
    Participant,
    check_population,
    draw_participant,
    draw_trial,
    expected_damping,
)
from controller.sim.plant import PlantConfig, Scene
from controller.sim.runner import TrialRun, run_trials
from controller.sources import OracleSource, RulesSource, SubtaskSource
from controller.subtask import DRIVING
from controller.trialfile import SUFFIX, write_trial


@dataclass(frozen=True)
class WorldSpec:
    """The simulated world's settable parameters (docs/simulation.md, "World parameters";
    `phrilab simulate --world KEY=VALUE,...`). Scales multiply the plant's defaults."""

    motor_whole_trial: bool = True  # the drill runs from arm to end (else from Driving on)
    sensor_noise_scale: float = 1.0  # x both F/T sensors' white noise
    bias_drift_scale: float = 1.0  # x both sensors' bias drift rate during a trial
    tare_residue_scale: float = 1.0  # x the bias left after the tare
    robot_bandwidth_scale: float = 1.0  # x the robot velocity loop's bandwidth a
    ff_learning_rate: float = FF_LEARNING_RATE  # expected damping: share of the gap per trial
    register_surface: bool = True  # the controller is given the surface position at arm
    register_stiffness: bool = True  # ... and the workpiece's contact stiffness
    stiffness_registration_sd: float = 0.1  # lognormal sigma of the registered k_e's error

    def validate(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"world {f.name} must be a number >= 0, got {value!r}")
        for name in ("sensor_noise_scale", "robot_bandwidth_scale"):
            if getattr(self, name) <= 0:
                raise InputError(f"world {name} must be > 0")
        if self.ff_learning_rate > 1:
            raise InputError(f"world ff_learning_rate must be 0-1, got {self.ff_learning_rate}")

    def plant_config(self, rate_hz: float) -> PlantConfig:
        base = PlantConfig(rate_hz=rate_hz)
        rob, sen, drill = base.robot, base.sensors, base.drill
        return replace(
            base,
            robot=replace(rob, bandwidth_rad_s=rob.bandwidth_rad_s * self.robot_bandwidth_scale),
            sensors=replace(
                sen,
                noise_n=sen.noise_n * self.sensor_noise_scale,
                drift_sd_nps=sen.drift_sd_nps * self.bias_drift_scale,
                tare_residue_sd_n=sen.tare_residue_sd_n * self.tare_residue_scale,
            ),
            drill=replace(drill, motor_whole_trial=self.motor_whole_trial),
        )


def parse_world(text: str) -> WorldSpec:
    """'KEY=VALUE,KEY=VALUE' (WorldSpec fields; booleans as true/false/1/0) -> WorldSpec."""
    known = {f.name: f for f in fields(WorldSpec)}
    changes: dict[str, Any] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        key, sep, raw = part.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise InputError(
                f"--world: expected KEY=VALUE with KEY one of {', '.join(known)} (got {part!r})"
            )
        raw = raw.strip().lower()
        if isinstance(getattr(WorldSpec(), key), bool):
            if raw not in ("true", "false", "1", "0", "on", "off"):
                raise InputError(f"--world: {key} must be true or false (got {raw!r})")
            changes[key] = raw in ("true", "1", "on")
        else:
            try:
                changes[key] = float(raw)
            except ValueError:
                raise InputError(f"--world: {key} must be a number (got {raw!r})") from None
    world = WorldSpec(**changes)
    world.validate()
    return world


def driving_damping(cond: Condition) -> float:
    """The damping (N s/m) a person feels while driving under this condition: the Driving
    value of a subtask schedule, the mean of a distance schedule's two ends."""
    if cond.schedule == "distance":
        return float(np.mean(cond.b))
    return float(cond.b[DRIVING] if cond.schedule == "subtask" else cond.b[0])


@dataclass(frozen=True)
class StudySpec:
    """What to simulate."""

    name: str
    participants: int
    conditions: tuple[str, ...]
    reps: int
    material: str  # preset name or material file
    rpm: float
    surface_m: float  # workpiece surface distance from the start position
    population: str  # which population the participants are drawn from
    seed: int = 1
    labels: str = "oracle"  # oracle, rules, or a model file
    rate_hz: float = 500.0
    profile: str = POPULATION  # or FAST_PARTICIPANT: everyone is the quick test profile
    expected_damping_nspm: tuple[float, float] = (120.0, 280.0)  # expected before trial 1
    world: WorldSpec = field(default_factory=WorldSpec)
    paired: bool = False  # trial seeds by participant and repetition, the same in every condition

    def validate(self) -> None:
        if self.participants < 1:
            raise InputError(f"participants must be >= 1, got {self.participants}")
        if self.reps < 1:
            raise InputError(f"reps must be >= 1, got {self.reps}")
        if not self.conditions:
            raise InputError("at least one condition is needed")
        if not (np.isfinite(self.rpm) and 100 <= self.rpm <= 30000):
            raise InputError(f"rpm must be between 100 and 30000, got {self.rpm}")
        if not (np.isfinite(self.surface_m) and 0.05 <= self.surface_m <= 0.4):
            raise InputError(f"surface distance must be 0.05-0.4 m, got {self.surface_m}")
        if self.profile not in PARTICIPANTS:
            raise InputError(
                f"unknown participant profile {self.profile!r} ({', '.join(PARTICIPANTS)})"
            )
        check_population(self.population)
        check_rate(self.rate_hz)
        self.world.validate()


PRESETS: dict[str, StudySpec] = {
    # Training study (Sirintuna et al.): 7 participants, position-based controllers T1-T3,
    # 1 cm plywood, a 2000 rpm drill.
    "paper-training": StudySpec(
        name="paper-training",
        participants=7,
        conditions=("T1", "T2", "T3"),
        reps=4,
        material="plywood",
        rpm=2000.0,
        surface_m=0.18,
        population="training",
        # Practised on b = 711-2250 N s/m, these participants expect a much stiffer robot.
        expected_damping_nspm=(300.0, 700.0),
    ),
    # Testing study (the paper's): 12 new participants, C1-C3, 1 cm cardboard, 4500 rpm.
    "paper-testing": StudySpec(
        name="paper-testing",
        participants=12,
        conditions=("C1", "C2", "C3"),
        reps=4,
        material="cardboard",
        rpm=4500.0,
        surface_m=0.22,
        population="testing",
    ),
}


def preset(name: str, **overrides: Any) -> StudySpec:
    """A preset with overrides (None values are ignored)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r} (presets: {', '.join(PRESETS)})")
    changes = {k: v for k, v in overrides.items() if v is not None}
    spec = replace(PRESETS[name], **changes)
    spec.validate()
    return spec


def _seed(*parts: object) -> int:
    """A stable 63-bit seed from any parts (no Python hash randomisation)."""
    digest = hashlib.sha256(repr(parts).encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@dataclass(frozen=True)
class PlannedTrial:
    trial_id: int
    participant: str
    participant_index: int
    slot: int  # position in the participant's order, 1-based
    condition: str
    rep: int  # repetition of this condition, 1-based
    seed: int
    expected_damping_nspm: float = 0.0  # what the person expects of the robot in this trial
    registered_stiffness_npm: float = float("nan")  # k_e given to the controller (NaN: none)

    @property
    def file_name(self) -> str:
        return f"{self.participant}-{self.slot:02d}-{self.condition}{SUFFIX}"


@dataclass
class StudyPlan:
    spec: StudySpec
    participants: list[Participant]
    order: list[str]
    trials: list[PlannedTrial]
    material: Material
    conditions: dict[str, Condition]


def plan_study(spec: StudySpec, extra_conditions: dict[str, Condition] | None = None) -> StudyPlan:
    """Participants, the shared seeded order and every trial's seed."""
    spec.validate()
    material = load_material(spec.material)
    conds = {c.name: c for c in resolve(spec.conditions, extra_conditions)}
    people = []
    for i in range(spec.participants):
        code = f"P{i + 1:02d}"
        if spec.profile == FAST_PARTICIPANT:
            people.append(replace(FAST, code=code))
        else:
            rng = np.random.default_rng(_seed("participant", spec.population, spec.seed, i))
            people.append(draw_participant(rng, code, spec.expected_damping_nspm, spec.population))
    slots = [c for c in spec.conditions for _ in range(spec.reps)]
    perm = np.random.default_rng(_seed("order", spec.seed)).permutation(len(slots))
    order = [slots[i] for i in perm]
    world = spec.world
    # What each person expects of the robot adapts over their trials, in their order, to the
    # Driving damping the conditions gave them (deterministic: no trial waits for another).
    felt = [driving_damping(conds[c]) for c in order]
    trials = []
    tid = 0
    for pi, person in enumerate(people):
        seen: dict[str, int] = {}
        expect = expected_damping(person.ff_nspm, felt, world.ff_learning_rate)
        for slot, cond in enumerate(order, start=1):
            seen[cond] = seen.get(cond, 0) + 1
            tid += 1
            # Paired: the same draws for rep r of every condition (common random numbers).
            key = ("paired", seen[cond]) if spec.paired else (slot,)
            seed = _seed("trial", spec.population, spec.seed, pi, *key)
            k_reg = float("nan")
            if world.register_stiffness:
                reg = np.random.default_rng(
                    _seed("registration", spec.population, spec.seed, pi, *key)
                )
                error = world.stiffness_registration_sd * reg.standard_normal()
                k_reg = float(material.k_e_npm * np.exp(error))
            trials.append(
                PlannedTrial(
                    tid, person.code, pi, slot, cond, seen[cond], seed, expect[slot - 1], k_reg
                )
            )
    return StudyPlan(spec, people, order, trials, material, conds)


def make_source(labels: str, batch: int, rate_hz: float) -> SubtaskSource:
    """The subtask source named by `labels`: oracle, rules, or a model file."""
    if labels == "oracle":
        return OracleSource(batch)
    if labels == "rules":
        return RulesSource(batch, rate_hz)
    from controller.mlp import MlpSource, load_model  # only when asked for

    return MlpSource(load_model(labels, rate_hz=rate_hz), batch, batch_invariant=True)


def check_labels(labels: str, rate_hz: float) -> None:
    """Fail early (before any simulation) if `labels` names a bad model file."""
    if labels in ("oracle", "rules"):
        return
    if not Path(labels).suffix:
        raise InputError(f"unknown labels {labels!r} (oracle, rules, or a model file)")
    from controller.mlp import load_model

    load_model(labels, rate_hz=rate_hz)


def _scenes(plan: StudyPlan, trials: Sequence[PlannedTrial]) -> list[Scene]:
    spec = plan.spec
    out = []
    for t in trials:
        person = plan.participants[t.participant_index]
        rng = np.random.default_rng(t.seed)
        intent = replace(draw_trial(person, rng), ff_nspm=t.expected_damping_nspm)
        out.append(
            Scene(
                participant=person,
                intent=intent,
                material=plan.material,
                rpm=spec.rpm,
                surface_m=spec.surface_m,
                seed=int(rng.integers(1 << 62)),
                surface_registered=spec.world.register_surface,
                stiffness_npm=t.registered_stiffness_npm,
            )
        )
    return out


def simulate_planned(
    plan: StudyPlan,
    trials: Sequence[PlannedTrial],
    progress: Callable[[int], None] | None = None,
) -> list[TrialRun]:
    """Run these planned trials as one batch in this process."""
    spec = plan.spec
    scenes = _scenes(plan, trials)
    conds = [plan.conditions[t.condition] for t in trials]
    loop_config = LoopConfig(rate_hz=spec.rate_hz)
    return run_trials(
        scenes,
        conds,
        lambda b, r: make_source(spec.labels, b, r),
        loop_config,
        spec.world.plant_config(spec.rate_hz),
        trial_ids=[t.trial_id for t in trials],
        progress=progress,
    )


_done_counter: Any = None


def _init_worker(counter: Any) -> None:
    global _done_counter
    _done_counter = counter


def _count(k: int) -> None:
    if _done_counter is not None:
        with _done_counter.get_lock():
            _done_counter.value += k


def _worker(args: tuple[StudySpec, list[int]]) -> list[TrialRun]:
    spec, ids = args
    plan = plan_study(spec)
    wanted = set(ids)
    return simulate_planned(plan, [t for t in plan.trials if t.trial_id in wanted], _count)


@dataclass
class StudyResult:
    plan: StudyPlan
    runs: list[TrialRun]
    wall_s: float
    metrics: list[dict[str, float | None] | None] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)  # the trial table (analysis.trials)

    @property
    def simulated_s(self) -> float:
        return float(sum(len(r.records) for r in self.runs)) / self.plan.spec.rate_hz


def simulate_study(
    spec: StudySpec,
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Simulate the whole study; `jobs` worker processes (0 = one per CPU, 1 = in process)."""
    (result,) = simulate_studies([spec], jobs, progress)  # runs the generator to its end
    return result


def simulate_studies(
    specs: Sequence[StudySpec],
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Iterator[StudyResult]:
    """Simulate several studies over one pool of `jobs` worker processes (0 = one per CPU,
    1 = in process), yielding each StudyResult in order as soon as its trials are done (its
    wall_s counts from the start); progress(done, total) over the trials of all of them."""
    plans = [plan_study(spec) for spec in specs]
    for spec in specs:
        check_labels(spec.labels, spec.rate_hz)
    jobs = jobs or min(os.cpu_count() or 1, 4)
    total = sum(len(p.trials) for p in plans)
    t0 = time.perf_counter()
    if min(jobs, total) <= 1:
        done = [0]

        def tick(k: int) -> None:
            done[0] += k
            if progress:
                progress(done[0], total)

        for plan in plans:
            runs = simulate_planned(plan, plan.trials, tick)
            yield _result(plan, runs, time.perf_counter() - t0)
        return
    # Interleave trials so every worker gets a similar mix of conditions; studies in order.
    parts = [
        [[t.trial_id for t in plan.trials[i::jobs]] for i in range(min(jobs, len(plan.trials)))]
        for plan in plans
    ]
    ctx = multiprocessing.get_context("spawn")
    counter = ctx.Value("q", 0)
    with ProcessPoolExecutor(
        min(jobs, total), ctx, initializer=_init_worker, initargs=(counter,)
    ) as pool:
        futures = [
            [pool.submit(_worker, (plan.spec, p)) for p in study_parts]
            for plan, study_parts in zip(plans, parts, strict=True)
        ]
        for k, plan in enumerate(plans):
            mine = futures[k]
            while not all(f.done() for f in mine):
                wait(mine, timeout=0.25)
                if progress:
                    progress(int(counter.value), total)
            by_id: dict[int, TrialRun] = {}
            for ids, fut in zip(parts[k], mine, strict=True):
                for tid, run in zip(ids, fut.result(), strict=True):
                    by_id[tid] = run
            futures[k] = []  # the caller may drop this study's records once it has them
            yield _result(plan, [by_id[t.trial_id] for t in plan.trials], time.perf_counter() - t0)


def _result(plan: StudyPlan, runs: list[TrialRun], wall_s: float) -> StudyResult:
    result = StudyResult(plan, runs, wall_s)
    result.metrics = [analysis_metrics(r.records, plan.spec.rate_hz) for r in runs]
    result.rows = trial_rows(plan, runs)
    return result


def analysis_metrics(records: np.ndarray, rate_hz: float) -> dict[str, float | None] | None:
    """The paper's metrics on the ground-truth segments (None if a segment is missing)."""
    from analysis.metrics import signals_from_records, signals_metrics

    try:
        m = signals_metrics(signals_from_records(records))
    except InputError:
        return None
    return {k: (float(v) if np.isfinite(v) else None) for k, v in m.to_dict().items()}


def trial_rows(plan: StudyPlan, runs: Sequence[TrialRun]) -> list[dict[str, Any]]:
    """The trial table of a simulated study (analysis.trials.evaluate_trial, one attempt per
    slot), exactly the rows `phrilab analyze` gives for its folder."""
    from analysis.studysource import SIM_STATUS, model_sha256, subtask_source_name
    from analysis.trials import TrialMeta, evaluate_trial

    labels = plan.spec.labels
    source, sha = subtask_source_name(labels), model_sha256(labels)
    rows = []
    for t, run in zip(plan.trials, runs, strict=True):
        meta = TrialMeta(
            participant=t.participant,
            session=t.participant_index + 1,
            condition=t.condition,
            slot=t.slot,
            attempt=1,
            status=SIM_STATUS.get(run.outcome, run.outcome),
            trial_id=t.trial_id,
            rep=t.rep,
            status_reason=run.reason if run.outcome != "done" else None,
            subtask_source=source,
            model_sha256=sha,
            simulated=True,
        )
        rows.append(evaluate_trial(meta, run.records).row)
    return rows


SUMMARY_KEYS = (
    "effort_driving_j",
    "mean_f_h_driving_n",
    "mean_v_driving_mps",
    "peak_osc_amplitude_contact_mps",
    "peak_osc_amplitude_contact_boxcar_mps",
    "peak_osc_amplitude_steady_mps",
)
"""The metrics a study summary and its effects report (analysis.metrics keys)."""

REFERENCE = "C1"
"""The condition effects are relative to (else a study's first condition)."""


def reference_condition(conditions: Sequence[str]) -> str:
    """The condition a study's effects are relative to: REFERENCE if it has it, else its first."""
    return REFERENCE if REFERENCE in conditions else conditions[0]


def summarize(result: StudyResult) -> dict[str, Any]:
    """The study's summary, the paper's statistics (analysis.analyze.study_statistics):

    {"trials": N, "completed": N, "without_metrics": N, "reference": "C1",
     "conditions": {name: {metric: population mean of the participant means (None if no
        participant has a valid trial), "ci": {metric: {"low", "high"}} (95 % t interval over
        participants; None with fewer than 2), "n": valid trials, "n_participants": N,
        "excluded": [{"trial", "participant", "slot", "reason"}], "max_depth_mm": deepest hole
        of all its trials}},
     "effects": {metric: {name: relative change of the population mean against the reference}}}

    A trial counts when analysis.trials says it is valid (completed, reached the target, its
    metrics computed); every other trial is in "excluded" with its reason.
    """
    from analysis.analyze import study_statistics
    from analysis.trials import excluded

    plan = result.plan
    rows = result.rows or trial_rows(plan, result.runs)
    conditions = list(plan.spec.conditions)
    participants = [p.code for p in plan.participants]
    reference = reference_condition(conditions)
    document = study_statistics(rows, participants, conditions, reference)[0]
    deepest: dict[str, float] = {c: 0.0 for c in conditions}
    for t, run in zip(plan.trials, result.runs, strict=True):
        deepest[t.condition] = max(deepest[t.condition], run.hole_depth_m)
    dropped = excluded(rows)
    out: dict[str, Any] = {}
    for name in conditions:
        cell = document["conditions"][name]
        summary: dict[str, Any] = {k: cell[k]["mean"] for k in SUMMARY_KEYS}
        summary["n"] = cell["n_trials"]
        summary["n_participants"] = cell["n_participants"]
        summary["ci"] = {
            k: None
            if cell[k]["ci_low"] is None
            else {"low": cell[k]["ci_low"], "high": cell[k]["ci_high"]}
            for k in SUMMARY_KEYS
        }
        summary["excluded"] = [
            {
                "trial": e["trial_id"],
                "participant": e["participant"],
                "slot": e["slot"],
                "reason": e["reason"],
            }
            for e in dropped
            if e["condition"] == name
        ]
        # The deepest hole of the condition's trials, every trial counted (mm).
        summary["max_depth_mm"] = round(deepest[name] * 1e3, 4)
        out[name] = summary
    return {
        "trials": len(result.runs),
        "conditions": out,
        "completed": sum(r.outcome == "done" for r in result.runs),
        "without_metrics": sum(m is None for m in result.metrics),
        "reference": reference,
        "effects": {k: document["effects"][k] for k in SUMMARY_KEYS},
    }


# ---------------------------------------------------------------------------- draws


def draw_specs(spec: StudySpec, draws: int) -> list[StudySpec]:
    """`draws` independent studies of `spec`: draw d (0-based) has seed spec.seed + d, so new
    participants, order, intents and noise; draw 0 is `spec` itself."""
    if draws < 1:
        raise InputError(f"draws must be >= 1, got {draws}")
    return [replace(spec, seed=spec.seed + d) for d in range(draws)]


def over_draws(values: Sequence[float | None]) -> dict[str, Any]:
    """{"median", "low", "high", "n"}: the median and the 2.5 and 97.5 % percentiles (numpy's
    linear interpolation) of the draws that have a value, and how many do (None if none)."""
    have = np.array([v for v in values if v is not None], dtype=np.float64)
    if have.size == 0:
        return {"median": None, "low": None, "high": None, "n": 0}
    low, mid, high = np.percentile(have, [2.5, 50.0, 97.5])
    return {"median": float(mid), "low": float(low), "high": float(high), "n": int(have.size)}


def draws_document(
    specs: Sequence[StudySpec], summaries: Sequence[dict[str, Any]]
) -> dict[str, Any]:
    """What `phrilab simulate --draws N --json` prints, from every draw's summary:

    {"trials": N over all draws, "reference": "C1",
     "conditions": {name: {metric: median over draws of the population mean, "n": valid
        trials of all draws, "excluded": [{"draw", "trial", "participant", "slot", "reason"}],
        "max_depth_mm": deepest hole of all draws}},
     "effects": {metric: {name: {"median", "low", "high", "n"}}} (the relative change against
        the reference, per draw, over draws; see over_draws),
     "draws": [{"draw": 1-based, "seed", "effects": that draw's summary effects}]}
    """
    conditions = list(specs[0].conditions)
    reference = summaries[0]["reference"]
    pooled: dict[str, Any] = {}
    for name in conditions:
        cells = [s["conditions"][name] for s in summaries]
        row: dict[str, Any] = {k: over_draws([c[k] for c in cells])["median"] for k in SUMMARY_KEYS}
        row["n"] = sum(c["n"] for c in cells)
        row["excluded"] = [{"draw": d + 1, **e} for d, c in enumerate(cells) for e in c["excluded"]]
        row["max_depth_mm"] = max(c["max_depth_mm"] for c in cells)
        pooled[name] = row
    effects = {
        k: {c: over_draws([s["effects"][k][c] for s in summaries]) for c in conditions}
        for k in SUMMARY_KEYS
    }
    return {
        "trials": sum(s["trials"] for s in summaries),
        "reference": reference,
        "conditions": pooled,
        "effects": effects,
        "draws": [
            {"draw": d + 1, "seed": spec.seed, "effects": s["effects"]}
            for d, (spec, s) in enumerate(zip(specs, summaries, strict=True))
        ],
    }


EFFECT_FIGURE_METRICS = (
    ("effort_driving_j", "E_h^tot, Driving"),
    ("peak_osc_amplitude_contact_mps", "A_f^max, Contact (Hann)"),
    ("peak_osc_amplitude_contact_boxcar_mps", "A_f^max, Contact (plain FFT)"),
    ("peak_osc_amplitude_steady_mps", "A_f^max, steady drilling (Hann)"),
)
"""The panels of the draws' effects figure (metric key, title)."""


def draws_figure(document: dict[str, Any]) -> Any:
    """The effects of a draws document as a figure (analysis.figures.draw_effects_figure)."""
    from analysis.figures import draw_effects_figure

    per_draw = {
        k: {c: [d["effects"][k][c] for d in document["draws"]] for c in document["conditions"]}
        for k, _ in EFFECT_FIGURE_METRICS
    }
    return draw_effects_figure(EFFECT_FIGURE_METRICS, per_draw, document["reference"])


def simulate_draws(
    spec: StudySpec,
    draws: int,
    out: str | Path,
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Simulate `draws` independent studies of `spec` (draw_specs) over one worker pool and
    write them into the new folder `out`: draw-01/, draw-02/, ... (each a study folder, as
    write_study), draws.json (the spec, every draw's seed, folder and summary, and
    draws_document) and effects.png / effects.svg (draws_figure). Returns draws_document.
    Built in a hidden sibling folder and renamed into place: a failure leaves nothing."""
    from analysis.figures import render

    specs = draw_specs(spec, draws)
    with _new_folder(out) as tmp:
        summaries, entries = [], []
        t0 = time.perf_counter()
        for d, result in enumerate(simulate_studies(specs, jobs, progress)):
            folder = f"draw-{d + 1:02d}"
            write_study(result, tmp / folder)
            summary = summarize(result)
            summaries.append(summary)
            entries.append(
                {"draw": d + 1, "seed": result.plan.spec.seed, "folder": folder, "summary": summary}
            )
            del result  # its records are on disk now
        document = draws_document(specs, summaries)
        manifest = {
            "format": "phrilab-draws",
            "software_version": __version__,
            "spec": asdict(spec),
            "wall_s": time.perf_counter() - t0,
            "draws": entries,
            "document": document,
        }
        (tmp / "draws.json").write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n")
        png, svg = render(draws_figure(document))
        (tmp / "effects.png").write_bytes(png)
        (tmp / "effects.svg").write_bytes(svg)
    return document


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def trial_metadata(plan: StudyPlan, t: PlannedTrial, run: TrialRun) -> dict[str, Any]:
    spec = plan.spec
    person = plan.participants[t.participant_index]
    return {
        "kind": "simulated",
        "study": spec.name,
        "trial_id": t.trial_id,
        "participant": person.code,
        "participant_params": person.to_dict(),
        "slot": t.slot,
        "rep": t.rep,
        "condition": plan.conditions[t.condition].to_dict(),
        "material": plan.material.to_dict(),
        "rpm": spec.rpm,
        "surface_m": spec.surface_m,
        "surface_registered": spec.world.register_surface,
        "registered_stiffness_npm": _finite_or_none(t.registered_stiffness_npm),
        "expected_damping_nspm": t.expected_damping_nspm,
        "world": asdict(spec.world),
        "seed": t.seed,
        "labels": spec.labels,
        "rate_hz": spec.rate_hz,
        "software_version": __version__,
    }


@contextmanager
def _new_folder(out: str | Path) -> Iterator[Path]:
    """A hidden sibling of `out` to fill, renamed to `out` when the block ends without error
    (a failure leaves nothing). `out` must not exist or be empty: InputError otherwise."""
    dest = Path(out)
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise InputError(f"output folder {dest} exists and is not empty (never overwritten)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            dest.rmdir()
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_study(result: StudyResult, out: str | Path) -> Path:
    """Write the manifest and trial files into `out` (which must not exist or be empty)."""
    with _new_folder(out) as tmp:
        (tmp / "trials").mkdir()
        plan = result.plan
        entries = []
        for t, run, m in zip(plan.trials, result.runs, result.metrics, strict=True):
            meta = trial_metadata(plan, t, run)
            onsets = {k: (v if np.isfinite(v) else None) for k, v in run.onsets_s.items()}
            trailer = {
                "outcome": run.outcome,
                "reason": run.reason,
                "onsets_s": onsets,
                "hole_depth_m": run.hole_depth_m,
                "hole_at_target_m": _finite_or_none(run.extra.get("hole_at_target_m", np.nan)),
                "metrics": m,
            }
            write_trial(tmp / "trials" / t.file_name, run.records, meta, plan.spec.rate_hz, trailer)
            entries.append(
                {
                    "file": f"trials/{t.file_name}",
                    **asdict(t),
                    "registered_stiffness_npm": _finite_or_none(t.registered_stiffness_npm),
                    "outcome": run.outcome,
                    "records": len(run.records),
                    "onsets_s": onsets,
                    "max_depth_mm": round(run.hole_depth_m * 1e3, 4),
                    "hole_at_target_mm": _finite_or_none(
                        round(run.extra.get("hole_at_target_m", np.nan) * 1e3, 4)
                    ),
                    "metrics": m,
                }
            )
        manifest = {
            "format": "phrilab-study",
            "software_version": __version__,
            "spec": asdict(plan.spec),
            "material": plan.material.to_dict(),
            "conditions": {k: c.to_dict() for k, c in plan.conditions.items()},
            "order": plan.order,
            "participants": [p.to_dict() for p in plan.participants],
            "summary": summarize(result),
            "wall_s": result.wall_s,
            "trials": entries,
        }
        (tmp / "study.json").write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n")
    return Path(out)
