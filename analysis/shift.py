"""The domain-shift suite: the paper's central claim (a learned classifier needs no re-tuning
when users, drill and material change) tested where it can fail.

    phrilab evaluate --model model.phm --suite shift --json
    phrilab evaluate --source rules --suite shift --material my-board.json --json

    from analysis.shift import ShiftConfig, run_suite
    rows = run_suite(ShiftConfig(), mlp_labeller(model), cache="/tmp/studies")

Every row is the testing study's world (paper-testing: C1-C3, cardboard, 4500 rpm, the testing
population) with one thing changed: an unseen material (a material file; the shipped
`controller/data/materials/foam.json` by default), the spindle at 1000 and at 6000 rpm, both
force sensors' noise x3, their bias drift x3, the hesitant and slow population, a robot
velocity loop of half the bandwidth; and the unchanged world as the first row, for reference.

The studies run with perfect (oracle) labels in the loop, so the controller adapts as it
would with a perfect classifier and every source is scored offline on the very same trials
(a paired comparison); the testing study proper runs the classifier in the loop. Seeds: the
suite's studies use `seed` (default 101) for the testing (and hesitant) population; model
selection used the training population at seed 1 and the testing study is seed 2, so no
participant of the suite took part in either.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from analysis.cache import cached_trials
from analysis.evaluation import Evaluation, Labeller, evaluate
from analysis.study import StudySpec, WorldSpec, preset
from controller.sim.material import load_material

SUITE_SEED = 101
"""The suite's study seed (disjoint from selection's training seed 1 and the test's seed 2)."""
DEFAULT_MATERIAL = "data/materials/foam.json"
"""The shipped unseen material, in the controller package."""


def default_material() -> str:
    return str(resources.files("controller").joinpath(DEFAULT_MATERIAL))


@dataclass(frozen=True)
class ShiftConfig:
    """What the suite simulates: the testing study's world, smaller (participants x C1-C3 x
    reps), one shift per row."""

    seed: int = SUITE_SEED
    participants: int = 8
    reps: int = 2
    conditions: tuple[str, ...] = ("C1", "C2", "C3")
    materials: tuple[str, ...] = ()  # material files or presets; () = the shipped foam
    rpm: tuple[float, ...] = (1000.0, 6000.0)
    noise_scale: float = 3.0
    drift_scale: float = 3.0
    bandwidth_scale: float = 0.5
    population: str = "hesitant"


@dataclass(frozen=True)
class ShiftRow:
    name: str
    spec: StudySpec
    change: dict[str, Any] = field(default_factory=dict)  # what differs from the testing world


def shift_rows(config: ShiftConfig) -> list[ShiftRow]:
    """The suite's studies: the unchanged testing world first, then one shift each."""
    base = preset(
        "paper-testing",
        seed=config.seed,
        participants=config.participants,
        reps=config.reps,
        conditions=config.conditions,
    )
    base = replace(base, name="shift-testing")

    def world(**scales: Any) -> WorldSpec:
        return replace(base.world, **scales)

    rows = [ShiftRow("testing (no shift)", base)]
    for spec in config.materials or (default_material(),):
        mat = load_material(spec)  # a bad file fails here, before any simulation
        rows.append(
            ShiftRow(
                f"material {mat.name}",
                replace(base, name=f"shift-material-{mat.name}", material=spec),
                {"material": mat.to_dict()},
            )
        )
    for rpm in config.rpm:
        rows.append(
            ShiftRow(f"rpm {rpm:g}", replace(base, name=f"shift-rpm{rpm:g}", rpm=rpm), {"rpm": rpm})
        )
    noise: dict[str, Any] = {"sensor_noise_scale": config.noise_scale}
    drift: dict[str, Any] = {"bias_drift_scale": config.drift_scale}
    bandwidth: dict[str, Any] = {"robot_bandwidth_scale": config.bandwidth_scale}
    pop = config.population
    rows += [
        ShiftRow(
            f"sensor noise x{config.noise_scale:g}",
            replace(base, name="shift-noise", world=world(**noise)),
            noise,
        ),
        ShiftRow(
            f"bias drift x{config.drift_scale:g}",
            replace(base, name="shift-drift", world=world(**drift)),
            drift,
        ),
        ShiftRow(
            f"{pop} population",
            replace(base, name=f"shift-{pop}", population=pop),
            {"population": pop},
        ),
        ShiftRow(
            f"robot bandwidth x{config.bandwidth_scale:g}",
            replace(base, name="shift-bandwidth", world=world(**bandwidth)),
            bandwidth,
        ),
    ]
    for row in rows:
        row.spec.validate()
    return rows


def row_figures(name: str, ev: Evaluation) -> dict[str, Any]:
    """One row of the suite's JSON."""
    events = ev.events
    return {
        "name": name,
        "raw_accuracy": ev.raw["overall"].accuracy,
        "processed_accuracy": ev.processed["overall"].accuracy,
        "delay_ms_median": ev.delay_ms_median,
        "false_transitions_per_trial": None
        if events is None
        else events.false_transitions_per_trial,
        "early_detections": None if events is None else events.early_detections,
        "delay_ms_median_driving": ev.delays["driving"].median,
        "delay_ms_median_contact": ev.delays["contact"].median,
        "misses": {k: s.misses for k, s in ev.delays.items()},
        "processed_by_condition": {
            k: m.accuracy for k, m in ev.processed.items() if k != "overall"
        },
        "trials": len(ev.trials),
    }


def run_suite(
    config: ShiftConfig,
    labeller: Labeller,
    *,
    source: str = "mlp",
    cache: str | Path | None = None,
    jobs: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """{"rows": [{"name", "raw_accuracy", "processed_accuracy", "delay_ms_median",
    "false_transitions_per_trial", ...}], "source", "seed", ...}."""
    rows = shift_rows(config)
    out = []
    for row in rows:
        if progress:
            progress(f"{row.name}: simulating or reading {row.spec.name}")
        trials = cached_trials(row.spec, cache, jobs=jobs)
        ev = evaluate(trials, labeller, source=source)
        out.append({**row_figures(row.name, ev), "change": row.change})
    return {
        "source": source,
        "seed": config.seed,
        "participants": config.participants,
        "reps": config.reps,
        "conditions": list(rows[0].spec.conditions),
        "rows": out,
    }


def format_suite(result: dict[str, Any]) -> str:
    """The suite as a text table (accuracies in %)."""
    lines = [
        f"{result['source']}: shift suite, seed {result['seed']}, {result['participants']} "
        f"participants x {','.join(result['conditions'])} x {result['reps']}",
        f"{'row':>26} {'raw %':>7} {'proc %':>7} {'delay ms':>9} {'false/trial':>11} {'early':>6}",
    ]
    for r in result["rows"]:
        d = r["delay_ms_median"]
        lines.append(
            f"{r['name']:>26} {r['raw_accuracy'] * 100:7.2f} {r['processed_accuracy'] * 100:7.2f} "
            f"{'-' if d is None else f'{d:.0f}':>9} {r['false_transitions_per_trial']:11.2f} "
            f"{r['early_detections']:6d}"
        )
    return "\n".join(lines)
