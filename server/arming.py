"""What arming a trial sends the controller: the `arm` command's fields, built once from
the trial row and the operator's request.

The condition goes as the protocol stored it (`Condition.to_dict()` when the protocol was
made); the controller validates it at its channel. The classifier model, when the trial runs
one, is carried as a typed `ModelChoice` so the trial row records which model ran.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from controller.errors import InputError
from server.models import Trial, active_model
from server.registry import model_path
from server.schemas import TrialArm

DETECT_SURFACE = "detect"
"""surface_x_m of an arm command whose surface the controller finds at Contact."""


@dataclass(frozen=True)
class ModelChoice:
    """The classifier model a trial runs with."""

    path: Path
    """The file the controller loads (absolute)."""
    sha256: str
    """SHA-256 of the file, hex."""
    model_id: int | None
    """Its id in the registry (None: a file given by path)."""
    name: str = ""
    """Its registry name (or the file's name)."""


@dataclass(frozen=True)
class ArmOrder:
    """One trial's arm command."""

    trial_id: int
    condition: dict[str, Any]
    """The protocol's condition snapshot, as stored."""
    target_depth_m: float
    surface_x_m: float | None
    """Calibrated workpiece surface, m (None: the controller detects it at Contact)."""
    source: str
    """The subtask source: oracle, rules or model."""
    model: ModelChoice | None

    @property
    def source_text(self) -> str:
        """What the trial row records as its subtask source: `oracle`, `rules` or
        `model NAME sha256:HASH12`."""
        if self.model is None:
            return self.source
        return f"model {self.model.name} sha256:{self.model.sha256[:12]}"

    def fields(self) -> dict[str, Any]:
        """The arm command's fields."""
        out: dict[str, Any] = {
            "trial_id": self.trial_id,
            "condition": self.condition,
            "target_depth_m": self.target_depth_m,
            "surface_x_m": DETECT_SURFACE if self.surface_x_m is None else self.surface_x_m,
            "source": self.source,
        }
        if self.model is not None:
            out["model"] = str(self.model.path)
        return out

    def details(self) -> dict[str, Any]:
        """What the `arm` operator event records: the fields but the condition (the trial
        row holds it)."""
        return {k: v for k, v in self.fields().items() if k != "condition"}


def arm_order(
    s: Session, trial: Trial, body: TrialArm, data_dir: Path, *, simulated: bool = True
) -> ArmOrder:
    """The trial's arm command. The source: as given; else the registry's active model (or
    the given model file); else the simulation's ground truth (oracle), which only a
    `simulated` robot has. InputError naming the field the request or the condition lacks."""
    condition = trial.condition
    if condition.get("schedule") == "distance" and body.surface_x_m is None:
        raise InputError(
            f"surface_x_m: condition {trial.condition_name!r} has a distance schedule, "
            "so arming needs the calibrated surface position"
        )
    registered = None
    if body.source in (None, "model") and not body.model:
        registered = active_model(s)
    source = body.source or ("model" if body.model or registered else "oracle")
    if source == "oracle" and not simulated:
        raise InputError(
            "source: the simulation ground truth (oracle) exists only with the simulated robot"
            + (
                ": choose rules or a model"
                if body.source
                else ": no model is active, so choose rules or activate a model"
            )
        )
    model: ModelChoice | None = None
    if source == "model" and registered is not None:
        path = model_path(data_dir, registered).resolve()
        model = ModelChoice(
            path=path, sha256=registered.sha256, model_id=registered.id, name=registered.name
        )
    elif source == "model":
        if not body.model:
            raise InputError(
                "model: source 'model' needs a model file (or an active registered model)"
            )
        path = Path(body.model)
        if not path.is_file():
            raise InputError(f"model: no model file {body.model!r}")
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        model = ModelChoice(path=path.resolve(), sha256=digest, model_id=None, name=path.name)
    elif body.model:
        raise InputError(f"model: a model file needs source 'model', not {source!r}")
    return ArmOrder(
        trial_id=trial.id,
        condition=condition,
        target_depth_m=trial.target_depth_m,
        surface_x_m=body.surface_x_m,
        source=source,
        model=model,
    )
