"""Model selection on training-domain data only (issue 12: the evaluation protocol).

    python benchmarks/select_model.py --cache /tmp/studies --out /tmp/selection

    from analysis.selection import selection_split, select_model, CANDIDATES
    fit, select = selection_split(cache="/tmp/studies")
    table = select_model(fit, select, CANDIDATES, models_dir="/tmp/selection/models")

The data: the training domain of the paper (T1-T3, plywood, 2000 rpm, the training
population), 14 participants of `paper-training` (seed 1). Participants P01-P07 are exactly
the paper-training study (the same seeds: a participant's and a trial's randomness depend on
the population, the study seed and the participant's index only): every candidate is fitted on
them (the trial-wise 75/25 split inside them picks the epoch). P08-P14, seven more training
participants the models never see, score the candidates: processed accuracy first (the label
the adaptation uses), the raw accuracy, delays and false transitions beside it. The testing
study is not touched here; it is evaluated once, with the chosen configuration, afterwards.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from analysis.cache import cached_trials
from analysis.datasets import DatasetConfig, LabelledTrial
from analysis.evaluation import Evaluation, evaluate, mlp_labeller
from analysis.rules import selection_figures
from analysis.study import StudySpec, preset
from analysis.training import AugmentConfig, TrainConfig, paper_config, save_model, train
from controller.errors import InputError
from controller.mlp import MlpModel, load_model

SELECTION_PARTICIPANTS = 14
FIT_PARTICIPANTS = 7  # P01-P07: the paper-training study itself
SELECTION_SEED = 1


def selection_spec(seed: int = SELECTION_SEED) -> StudySpec:
    """The training-domain study of the selection: paper-training with 14 participants."""
    return preset("paper-training", participants=SELECTION_PARTICIPANTS, seed=seed)


def split_participants(
    trials: Sequence[LabelledTrial], n_fit: int = FIT_PARTICIPANTS
) -> tuple[list[LabelledTrial], list[LabelledTrial]]:
    """(fit, select): the first n_fit participants (in code order) and the others."""
    people = sorted({t.participant for t in trials})
    if len(people) <= n_fit:
        raise InputError(f"{len(people)} participants: need more than {n_fit} to hold some out")
    fit_people = set(people[:n_fit])
    fit = [t for t in trials if t.participant in fit_people]
    return fit, [t for t in trials if t.participant not in fit_people]


def selection_split(
    cache: str | Path | None = None, *, jobs: int = 0, seed: int = SELECTION_SEED
) -> tuple[list[LabelledTrial], list[LabelledTrial]]:
    """The fitting and the selection trials (simulated, or read from `cache`)."""
    return split_participants(cached_trials(selection_spec(seed), cache, jobs=jobs))


BUDGET_STRIDE = 20
"""Windows every 40 ms for the candidates (a 120 ms window: they overlap by two thirds): a
shared, loaded 2-core machine trains each in minutes."""
BUDGET_EPOCHS = 20
BUDGET_PATIENCE = 3


def _config(
    transform: str,
    *,
    v_gain: tuple[float, float] = (1.0, 1.0),
    flip: float = 0.0,
    f_offset_n: float = 0.0,
) -> TrainConfig:
    return TrainConfig(
        epochs=BUDGET_EPOCHS,
        patience=BUDGET_PATIENCE,
        dataset=DatasetConfig(stride=BUDGET_STRIDE, transform=transform),
        augment=AugmentConfig(v_gain=v_gain, flip=flip, f_offset_n=f_offset_n),
    )


CANDIDATES: dict[str, TrainConfig] = {
    # The paper's features, standardised (no transform, no augmentation) at the budget.
    "standard": _config("standard"),
    # asinh: sub-newton forces (a resting hand, a light grip) stay visible beside a 40 N
    # push; flip: driving backwards (a correction, pulling the robot back) is still Driving.
    "asinh+flip": _config("asinh", flip=0.5),
    # The configuration shipped before this protocol (chosen on a testing-domain study).
    "asinh+vgain1-4+flip": _config("asinh", v_gain=(1.0, 4.0), flip=0.5),
}
"""The configurations compared, each with the reason it is a candidate (not its score)."""

PAPER = "paper"
"""`paper_config()`: every window, standardised features, no augmentation, all 80 epochs."""


@dataclass
class Scored:
    name: str
    config: TrainConfig
    model: MlpModel
    select: Evaluation
    path: Path | None = None

    def row(self) -> dict[str, Any]:
        info = self.model.header.get("training", {})
        return {
            "name": self.name,
            "model": None if self.path is None else str(self.path),
            "best_epoch": info.get("best_epoch"),
            "epochs_run": info.get("epochs_run"),
            "train_s": info.get("train_s"),
            "inner_validation_accuracy": self.model.header.get("validation", {}).get("accuracy"),
            **selection_figures(self.select),
        }


def score_model(model: MlpModel, select: Sequence[LabelledTrial]) -> Evaluation:
    return evaluate(select, mlp_labeller(model), source="mlp")


def choose(scored: Sequence[Scored]) -> Scored:
    """The best processed accuracy on the selection participants, then raw accuracy."""
    if not scored:
        raise InputError("no candidates to choose from")
    return max(
        scored,
        key=lambda s: (s.select.processed["overall"].accuracy, s.select.raw["overall"].accuracy),
    )


def fit_model(
    name: str,
    config: TrainConfig,
    fit: Sequence[LabelledTrial],
    models_dir: str | Path | None = None,
) -> tuple[MlpModel, Path | None]:
    """Train `config` on `fit`; with `models_dir` the model is NAME.phm there, and a model
    already there is read instead (a resumed selection; its config must be `config`)."""
    path = None if models_dir is None else Path(models_dir) / f"{name}.phm"
    if path is not None and path.exists():
        model = load_model(path)
        stored = model.header.get("training", {}).get("config", {})
        if stored != json_ready(config.to_dict()):
            raise InputError(f"{path} was trained with another configuration than {name!r}")
        return model, path
    trained = train(list(fit), config)
    if path is not None:
        save_model(trained, path)
    return trained.to_model(), path


def json_ready(obj: Any) -> Any:
    """Tuples as lists (what a model header's JSON gives back)."""
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    return obj


def select_model(
    fit: Sequence[LabelledTrial],
    select: Sequence[LabelledTrial],
    candidates: dict[str, TrainConfig],
    *,
    seed: int = 1,
    models_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Scored]:
    """Train every candidate on `fit` (seeded), score it on `select`; rows in input order."""
    out = []
    for name, config in candidates.items():
        cfg = replace(config, seed=seed)
        if progress:
            progress(f"training {name}")
        model, path = fit_model(name, cfg, fit, models_dir)
        ev = score_model(model, select)
        out.append(Scored(name, cfg, model, ev, path))
        if progress:
            f = selection_figures(ev)
            progress(
                f"{name}: processed {f['processed_accuracy'] * 100:.2f} %, raw "
                f"{f['raw_accuracy'] * 100:.2f} %"
            )
    return out


def paper_candidate() -> dict[str, TrainConfig]:
    return {PAPER: paper_config()}
