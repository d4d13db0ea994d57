"""What arming a trial sends the controller: the `arm` command's fields, built once from
the trial row and the operator's request.

The condition goes as the protocol stored it (`Condition.to_dict()` when the protocol was
made); the controller validates it at its channel. The classifier model, when the trial runs
one, is carried as a typed `ModelChoice` so the trial row records which model ran.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.errors import InputError
from server.models import ClassifierModel, Trial, active_model
from server.registry import model_path
from server.schemas import TrialArm

HEX64 = re.compile(r"[0-9a-f]{64}")
DETECT_SURFACE = "detect"
"""surface_x_m of an arm command whose surface the controller finds at Contact."""


@dataclass(frozen=True)
class ModelChoice:
    """The classifier model a trial runs with."""

    path: Path
    """The file the controller loads (absolute)."""
    sha256: str
    """SHA-256 of the file, hex."""
    model_id: int
    """Its id in the registry."""
    name: str = ""
    """Its registry name."""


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


def registered_model(s: Session, body: TrialArm) -> ClassifierModel:
    """The registered model the request names: `model_id`, or `model` as a registered model's
    id, SHA-256, its file in the registry (`<sha256>.phm`, what an arm event records) or its
    name. Never a file the server would read: InputError naming the field otherwise."""
    if body.model_id is not None:
        row = s.get(ClassifierModel, body.model_id)
        if row is None:
            raise InputError(f"model_id: no registered model with id {body.model_id}")
        return row
    ref = (body.model or "").strip()
    name = ref.rsplit("/", 1)[-1]
    digest = name.removesuffix(".phm").lower()
    if ref.isdigit() and len(ref) < 19:
        row = s.get(ClassifierModel, int(ref))
        if row is not None:
            return row
    if HEX64.fullmatch(digest):
        row = s.scalar(select(ClassifierModel).where(ClassifierModel.sha256 == digest))
        if row is not None:
            return row
    if "/" not in ref:
        rows = s.scalars(select(ClassifierModel).where(ClassifierModel.name == ref)).all()
        if len(rows) == 1:
            return rows[0]
        if len(rows) > 1:
            raise InputError(
                f"model: {len(rows)} registered models are named {ref!r}: give model_id"
            )
    raise InputError(
        f"model: {ref[:80]!r} is not a registered model; the server loads no file by path: "
        "register it (POST /api/models) and arm with its model_id"
    )


def arm_order(
    s: Session, trial: Trial, body: TrialArm, data_dir: Path, *, simulated: bool = True
) -> ArmOrder:
    """The trial's arm command. The source: as given; else the registered model named (or the
    registry's active one); else the simulation's ground truth (oracle), which only a
    `simulated` robot has. InputError naming the field the request or the condition lacks."""
    condition = trial.condition
    if condition.get("schedule") == "distance" and body.surface_x_m is None:
        raise InputError(
            f"surface_x_m: condition {trial.condition_name!r} has a distance schedule, "
            "so arming needs the calibrated surface position"
        )
    registered = None
    if body.model_id is not None or body.model:
        registered = registered_model(s, body)
    elif body.source in (None, "model"):
        registered = active_model(s)
    source = body.source or ("model" if registered is not None else "oracle")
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
    if source == "model":
        if registered is None:
            raise InputError("model_id: source 'model' needs a registered model (or an active one)")
        path = model_path(data_dir, registered).resolve()
        model = ModelChoice(
            path=path, sha256=registered.sha256, model_id=registered.id, name=registered.name
        )
    elif body.model_id is not None or body.model:
        raise InputError(f"model_id: a model needs source 'model', not {source!r}")
    return ArmOrder(
        trial_id=trial.id,
        condition=condition,
        target_depth_m=trial.target_depth_m,
        surface_x_m=body.surface_x_m,
        source=source,
        model=model,
    )
