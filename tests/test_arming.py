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


def test_arm_names_a_registered_model_never_a_server_path(
    dbsession: Session, tmp_path: Path
) -> None:
    row = register_model(dbsession, model_bytes(8), name="net8")
    dbsession.flush()
    c1 = trial(library()["C1"].to_dict(), "C1")
    by_id = arm_order(dbsession, c1, TrialArm(model_id=row.id), tmp_path)
    assert by_id.model is not None and (by_id.model.model_id, by_id.model.sha256) == (
        row.id,
        hashlib.sha256(model_bytes(8)).hexdigest(),
    )
    recorded = by_id.fields()["model"]  # what an older client replays from an arm event
    for ref in (str(row.id), row.sha256, recorded, "net8"):
        assert arm_order(dbsession, c1, TrialArm(model=ref), tmp_path).model == by_id.model
    outside = tmp_path / "m.phm"
    outside.write_bytes(model_bytes(9))  # a real model file, but not registered
    for path in (str(outside), "/etc/shadow", "/no/such/file"):
        with pytest.raises(InputError, match="^model: .* is not a registered model"):
            arm_order(dbsession, c1, TrialArm(model=path), tmp_path)
    with pytest.raises(InputError, match="^model_id: no registered model with id 999"):
        arm_order(dbsession, c1, TrialArm(model_id=999), tmp_path)
    with pytest.raises(InputError, match="^model_id: a model needs source 'model'"):
        arm_order(dbsession, c1, TrialArm(model_id=row.id, source="rules"), tmp_path)
