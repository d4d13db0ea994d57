"""server/arming.py: the arm command sends the condition exactly as the protocol stored it,
and carries the classifier model as typed fields (its path for the controller, its hash and
registry id for the trial row), on SQLite and PostgreSQL."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.orm import Session
from test_registry import model_bytes

from controller.conditions import library
from controller.errors import InputError
from server.arming import ModelChoice, arm_order
from server.models import Trial, activate_model
from server.registry import register_model
from server.schemas import TrialArm

DISTANCE = {  # what a protocol could hold: every field as stored, read back as stored
    **library()["T2"].to_dict(),
    "t_w_s": 0.5,
    "ramp": "minimum-jerk",
}


def trial(condition: dict[str, Any], name: str) -> Trial:
    return Trial(id=11, condition_name=name, condition=condition, target_depth_m=0.004)


def test_the_condition_goes_as_stored(dbsession: Session, tmp_path: Path) -> None:
    stored = copy.deepcopy(DISTANCE)
    order = arm_order(dbsession, trial(stored, "T2"), TrialArm(surface_x_m=0.21), tmp_path)
    assert order.condition is stored and order.condition == DISTANCE  # not parsed, not redone
    assert order.fields() == {
        "trial_id": 11,
        "condition": DISTANCE,
        "target_depth_m": 0.004,
        "surface_x_m": 0.21,
        "source": "oracle",
    }
    assert "condition" not in order.details() and order.details()["source"] == "oracle"


def test_a_distance_schedule_needs_the_surface(dbsession: Session, tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"^surface_x_m: condition 'T2' has a distance"):
        arm_order(dbsession, trial(DISTANCE, "T2"), TrialArm(), tmp_path)
    c1 = library()["C1"].to_dict()
    order = arm_order(dbsession, trial(c1, "C1"), TrialArm(), tmp_path)
    assert order.fields()["surface_x_m"] == "detect" and order.model is None


def test_the_active_model_is_typed_and_written_for_the_controller(
    dbsession: Session, tmp_path: Path
) -> None:
    row = register_model(dbsession, model_bytes(7), name="net7")
    activate_model(dbsession, row.id)
    dbsession.flush()
    order = arm_order(dbsession, trial(library()["C3"].to_dict(), "C3"), TrialArm(), tmp_path)
    assert order.source == "model" and isinstance(order.model, ModelChoice)
    assert (order.model.sha256, order.model.model_id) == (row.sha256, row.id)
    assert order.model.path.is_absolute() and order.model.path.read_bytes() == model_bytes(7)
    assert order.fields()["model"] == str(order.model.path)
    oracle = arm_order(
        dbsession, trial(library()["C3"].to_dict(), "C3"), TrialArm(source="oracle"), tmp_path
    )
    assert oracle.model is None and "model" not in oracle.fields()


def test_a_model_file_by_path(dbsession: Session, tmp_path: Path) -> None:
    path = tmp_path / "m.phm"
    path.write_bytes(model_bytes(8))
    order = arm_order(
        dbsession, trial(library()["C1"].to_dict(), "C1"), TrialArm(model=str(path)), tmp_path
    )
    assert order.model == ModelChoice(
        path=path.resolve(),
        sha256=hashlib.sha256(model_bytes(8)).hexdigest(),
        model_id=None,
        name="m.phm",
    )
    assert order.source_text == f"model m.phm sha256:{order.model.sha256[:12]}"
    with pytest.raises(InputError, match="^model: a model file needs source 'model'"):
        arm_order(
            dbsession,
            trial(library()["C1"].to_dict(), "C1"),
            TrialArm(model=str(path), source="rules"),
            tmp_path,
        )
