"""The classifier model registry: model files and their metrics in the trial database.

    phrilab train --data studies/training --out model.phm --register
    curl -H "Authorization: Bearer $T" --data-binary @model.phm \\
        -H "Content-Type: application/octet-stream" "http://127.0.0.1:8000/api/models?name=ann1"

A registered model is validated exactly as the controller will load it (numpy only), stored
with its SHA-256, and written once to `<data dir>/models/<sha256>.phm` for the controller to
load by path. One model at a time is active: arming a trial sends the active model to the
controller, and the trial records the model's id and hash.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.errors import InputError
from controller.mlp import model_from_bytes
from server.models import ClassifierModel, activate_model, active_model

MODELS_DIR = "models"


class DuplicateModel(InputError):
    """A model with these bytes is registered already."""


def describe(model: ClassifierModel) -> dict[str, Any]:
    """What the API shows of a registered model (without its bytes)."""
    loaded = model_from_bytes(model.data, model.name)
    header = {
        **loaded.describe(),
        "classes": loaded.header.get("classes"),
        "features": loaded.header.get("features"),
        "training": loaded.header.get("training"),
        "created": loaded.header.get("created"),
        "software_version": loaded.header.get("software_version"),
    }
    return {
        "id": model.id,
        "name": model.name,
        "sha256": model.sha256,
        "n_bytes": model.n_bytes,
        "active": model.active,
        "created_at": model.created_at,
        "activated_at": model.activated_at,
        "metrics": model.metrics,
        "training_fingerprint": model.training_fingerprint,
        "notes": model.notes,
        "evaluation": model.evaluation,
        "activation_reason": model.activation_reason,
        "header": header,
    }


def register_model(
    session: Session, data: bytes, name: str | None = None, notes: str | None = None
) -> ClassifierModel:
    """Validate and store a model file's bytes; InputError for a bad file or a duplicate."""
    if not data:
        raise InputError("empty model file")
    model = model_from_bytes(data, name or "uploaded model")  # the controller's own checks
    digest = hashlib.sha256(data).hexdigest()
    known = session.scalar(select(ClassifierModel).where(ClassifierModel.sha256 == digest))
    if known is not None:
        raise DuplicateModel(f"this model is registered already as model {known.id} ({known.name})")
    info = model.header
    row = ClassifierModel.from_bytes(
        (name or str(info.get("name") or "model"))[:128],
        data,
        metrics=_metrics(info),
        training_fingerprint=model.fingerprint,
    )
    row.notes = notes
    session.add(row)
    session.flush()
    return row


def _metrics(info: dict[str, Any]) -> dict[str, Any] | None:
    for key in ("validation", "metrics", "validation_metrics"):
        value = info.get(key)
        if isinstance(value, dict):
            return value
    return None


def model_path(data_dir: str | Path, model: ClassifierModel) -> Path:
    """The model's file for the controller, written once (content-addressed, atomic)."""
    folder = Path(data_dir) / MODELS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{model.sha256}.phm"
    if path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == model.sha256:
        return path
    tmp = folder / f".{model.sha256}.{os.getpid()}.part"
    with open(tmp, "wb") as f:
        f.write(model.data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)  # same content by construction: replacing a damaged copy is fine
    return path


def activate(session: Session, model_id: int) -> ClassifierModel:
    return activate_model(session, model_id)


def deactivate(session: Session) -> None:
    current = active_model(session)
    if current is not None:
        current.active = False


__all__ = [
    "DuplicateModel",
    "activate",
    "active_model",
    "deactivate",
    "describe",
    "model_path",
    "register_model",
]
