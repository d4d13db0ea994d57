"""Whole simulated studies: participants x conditions x repetitions, batched.

    phrilab simulate --preset paper-testing --seed 1 --out studies/testing
    phrilab simulate --preset paper-training --seed 1 --out studies/training

A study is specified by a `StudySpec` (a preset with overrides). Every participant performs
every condition `reps` times in one seeded order shared by all participants (as in the
paper). All trials run at once through the controller's loop code (`runner.run_trials`),
split over worker processes; each trial's randomness comes from its own seed, so the results
are bit-for-bit those of running each trial alone.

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
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller import __version__
from controller.admittance import check_rate
from controller.conditions import Condition, resolve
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
    profile: str = "population"  # or "fast": every participant is the quick test profile
    expected_damping_nspm: tuple[float, float] = (120.0, 280.0)  # expected before trial 1
    world: WorldSpec = field(default_factory=WorldSpec)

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
        if self.profile not in ("population", "fast"):
            raise InputError(f"unknown participant profile {self.profile!r} (population, fast)")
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
        if spec.profile == "fast":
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
            seed = _seed("trial", spec.population, spec.seed, pi, slot)
            k_reg = float("nan")
            if world.register_stiffness:
                reg = np.random.default_rng(
                    _seed("registration", spec.population, spec.seed, pi, slot)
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

    @property
    def simulated_s(self) -> float:
        return float(sum(len(r.records) for r in self.runs)) / self.plan.spec.rate_hz


def simulate_study(
    spec: StudySpec,
    jobs: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Simulate the whole study; `jobs` worker processes (0 = one per CPU, 1 = in process)."""
    plan = plan_study(spec)
    check_labels(spec.labels, spec.rate_hz)
    jobs = jobs or min(os.cpu_count() or 1, 4)
    t0 = time.perf_counter()
    n = len(plan.trials)
    jobs = min(jobs, n)
    if jobs <= 1:
        done = [0]

        def tick(k: int) -> None:
            done[0] += k
            if progress:
                progress(done[0], n)

        runs = simulate_planned(plan, plan.trials, tick)
    else:
        # Interleave trials so every worker gets a similar mix of conditions.
        parts = [[t.trial_id for t in plan.trials[i::jobs]] for i in range(jobs)]
        ctx = multiprocessing.get_context("spawn")
        counter = ctx.Value("q", 0)
        by_id: dict[int, TrialRun] = {}
        with ProcessPoolExecutor(jobs, ctx, initializer=_init_worker, initargs=(counter,)) as pool:
            futures = [pool.submit(_worker, (spec, p)) for p in parts]
            while not all(f.done() for f in futures):
                wait(futures, timeout=0.25)
                if progress:
                    progress(int(counter.value), n)
            for ids, fut in zip(parts, futures, strict=True):
                for tid, run in zip(ids, fut.result(), strict=True):
                    by_id[tid] = run
        runs = [by_id[t.trial_id] for t in plan.trials]
    wall = time.perf_counter() - t0
    result = StudyResult(plan, runs, wall)
    result.metrics = [analysis_metrics(r.records, spec.rate_hz) for r in runs]
    return result


def analysis_metrics(records: np.ndarray, rate_hz: float) -> dict[str, float | None] | None:
    """The paper's metrics on the ground-truth segments (None if a segment is missing)."""
    from analysis.metrics import signals_from_records, signals_metrics

    try:
        m = signals_metrics(signals_from_records(records))
    except InputError:
        return None
    return {k: (float(v) if np.isfinite(v) else None) for k, v in m.to_dict().items()}


SUMMARY_KEYS = (
    "effort_driving_j",
    "mean_f_h_driving_n",
    "mean_v_driving_mps",
    "peak_osc_amplitude_contact_mps",
)


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarize(result: StudyResult) -> dict[str, Any]:
    """{"trials": N, "conditions": {name: {metric: mean over trials}}} (+ counts)."""
    by_cond: dict[str, list[dict[str, float | None]]] = {c: [] for c in result.plan.spec.conditions}
    skipped = 0
    for t, m in zip(result.plan.trials, result.metrics, strict=True):
        if m is None:
            skipped += 1
        else:
            by_cond[t.condition].append(m)
    deepest: dict[str, float] = {c: 0.0 for c in by_cond}
    for t, run in zip(result.plan.trials, result.runs, strict=True):
        deepest[t.condition] = max(deepest[t.condition], run.hole_depth_m)
    conditions: dict[str, Any] = {}
    for name, rows in by_cond.items():
        conditions[name] = {k: _mean([r[k] for r in rows]) for k in SUMMARY_KEYS}
        conditions[name]["n"] = len(rows)
        # The deepest hole of the condition's trials, every trial counted (mm).
        conditions[name]["max_depth_mm"] = round(deepest[name] * 1e3, 4)
    return {
        "trials": len(result.runs),
        "conditions": conditions,
        "completed": sum(r.outcome == "done" for r in result.runs),
        "without_metrics": skipped,
    }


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


def write_study(result: StudyResult, out: str | Path) -> Path:
    """Write the manifest and trial files into `out` (which must not exist or be empty)."""
    dest = Path(out)
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise InputError(f"output folder {dest} exists and is not empty (never overwritten)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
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
        if dest.exists():
            dest.rmdir()
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest
