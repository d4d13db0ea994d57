"""The model gate: before a classifier model drives trials, it is evaluated on held-out
recordings of this station with the project's evaluation (analysis.evaluation), and the
result is stored with the model.

    result = evaluate_model(database_url, row, floor=0.8)
    # {"passed": False, "min_class_accuracy": 0.41, "per_class": {...}, ...}

Held out: the station's completed, valid, labelled trials (analysis.datasets.load_database)
the model was not trained on (its header's training `train_keys`). The verdict compares the
lowest per-class accuracy of the processed labels (what the loop acts on) with the floor
(station setting `model_floor`); below it, or with nothing to evaluate on, activation needs the
operator's reason (server.routes.models).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from analysis.datasets import load_database
from analysis.evaluation import evaluate, mlp_labeller
from controller.errors import InputError
from controller.mlp import model_from_bytes
from controller.subtask import NAMES
from server.models import ClassifierModel


def trained_on(row: ClassifierModel) -> set[str]:
    """Trial keys the model was trained on (empty when its header does not say)."""
    model = model_from_bytes(row.data, row.name)
    training = model.header.get("training") or {}
    dataset = training.get("dataset") if isinstance(training, dict) else None
    keys = dataset.get("train_keys") if isinstance(dataset, dict) else None
    return {str(k) for k in keys} if isinstance(keys, list) else set()


def evaluate_model(database_url: str, row: ClassifierModel, *, floor: float) -> dict[str, Any]:
    """The gate's evaluation document of a registered model (JSON-safe): per-class accuracy,
    detection delays (ms), false transitions, the trials used, the floor and the verdict.
    With no held-out recording to evaluate on, `passed` is False and `problem` says why."""
    out: dict[str, Any] = {
        "floor": floor,
        "evaluated_at": datetime.now(UTC).isoformat(),
        "passed": False,
        "problem": None,
    }
    model = model_from_bytes(row.data, row.name)
    seen = trained_on(row)
    try:
        trials = [t for t in load_database(database_url) if t.key not in seen]
        trials = [t for t in trials if round(t.rate_hz) == round(model.rate_hz)]
        if not trials:
            raise InputError(
                f"no held-out recording at the model's rate ({model.rate_hz:g} Hz) that it was "
                "not trained on"
            )
        ev = evaluate(trials, mlp_labeller(model), source=f"model {row.name}")
    except InputError as exc:
        out["problem"] = str(exc)
        return out
    overall = ev.processed["overall"]
    per_class = {NAMES[c]: float(overall.confusion[c][c]) for c in range(len(NAMES))}
    worst = min(per_class.values())
    doc = ev.to_json()
    out.update(
        passed=worst >= floor,
        min_class_accuracy=worst,
        accuracy=float(overall.accuracy),
        per_class=per_class,
        delay_ms=doc["delay_ms"],
        false_transitions=doc["events"]["false_transitions"],
        n_trials=len(trials),
        trial_keys=[t.key for t in trials],
    )
    return out


def verdict_text(evaluation: dict[str, Any]) -> str:
    """The evaluation in words, for a refusal or a confirmation."""
    if evaluation.get("problem"):
        return f"it could not be evaluated: {evaluation['problem']}"
    classes = ", ".join(f"{k} {100 * v:.0f}%" for k, v in evaluation["per_class"].items())
    return (
        f"per-class accuracy {classes} on {evaluation['n_trials']} held-out trial(s), "
        f"{evaluation['false_transitions']} false transition(s); the floor is "
        f"{100 * evaluation['floor']:.0f}%"
    )
