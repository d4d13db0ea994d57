"""The classifier model registry: upload, validation, one active model, the controller's copy,
on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy.orm import Session

from controller.mlp import encode_model, model_from_bytes
from server.models import ClassifierModel
from server.registry import model_path, register_model

TOKEN = "registry-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def model_bytes(seed: int = 0, rate_hz: float = 500.0) -> bytes:
    rng = np.random.default_rng(seed)
    sizes = [180, 75, 75, 75, 75, 75, 3]
    kernels = [
        rng.normal(0, 0.1, (a, b)).astype("f4") for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    biases = [np.zeros(b, "f4") for b in sizes[1:]]
    return encode_model(
        kernels,
        biases,
        mean=np.zeros(3),
        std=np.ones(3),
        window=60,
        rate_hz=rate_hz,
        info={
            "name": f"net{seed}",
            "validation": {"accuracy": 0.97},
            "created": "2026-01-01T00:00:00+00:00",
        },  # the same bytes on every call
    )


@pytest.fixture
def client(engine: Any, db_url: str, tmp_path: Path) -> Iterator[Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    settings = get_settings(
        data_dir=tmp_path / "data", database_url=db_url, operator_token=TOKEN, station="unit"
    )
    app = create_app(settings, ServerOptions(controller=False))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def upload(client: Any, data: bytes, name: str = "m") -> Any:
    headers = {**AUTH, "Content-Type": "application/octet-stream"}
    return client.post(f"/api/models?name={name}", content=data, headers=headers)


def test_upload_list_activate(client: Any) -> None:
    a = upload(client, model_bytes(1), "first")
    b = upload(client, model_bytes(2), "second")
    assert a.status_code == 201 and b.status_code == 201, (a.text, b.text)
    assert a.json()["metrics"] == {"accuracy": 0.97}
    assert a.json()["sha256"] == hashlib.sha256(model_bytes(1)).hexdigest()
    listed = client.get("/api/models", headers=AUTH).json()
    assert listed["count"] == 2 and listed["active_id"] is None
    for target in (a.json()["id"], b.json()["id"]):
        # The gate: no recording held out to evaluate on, so only with the operator's reason.
        refused = client.post(f"/api/models/{target}/activate", headers=AUTH)
        assert refused.status_code == 409, refused.text
        assert "could not be evaluated: the database" in refused.json()["detail"]
        assert client.get("/api/models", headers=AUTH).json()["active_id"] != target
        body = {"reason": "bench test"}
        done = client.post(f"/api/models/{target}/activate", headers=AUTH, json=body).json()
        assert done["active"] and done["activation_reason"] == "bench test"
        assert done["evaluation"]["passed"] is False
        now = client.get("/api/models", headers=AUTH).json()
        assert now["active_id"] == target
        assert sum(m["active"] for m in now["data"]) == 1  # never two active
    file = client.get(f"/api/models/{a.json()['id']}/file", headers=AUTH)
    assert file.content == model_bytes(1)
    assert client.post("/api/models/deactivate", headers=AUTH).json() == {"active_id": None}


def test_bad_models_are_refused_with_a_reason(client: Any) -> None:
    assert upload(client, b"").status_code == 422
    truncated = upload(client, model_bytes(3)[:-10])
    assert truncated.status_code == 422 and "detail" in truncated.json()
    foreign = upload(client, b"PK\x03\x04 not a model at all" * 10)
    assert foreign.status_code == 422
    assert upload(client, model_bytes(4)).status_code == 201
    duplicate = upload(client, model_bytes(4))
    assert duplicate.status_code == 409 and "registered already" in duplicate.json()["detail"]
    assert client.get("/api/models", headers=AUTH).json()["count"] == 1
    assert client.get("/api/models").status_code == 401  # the token is needed
    assert client.post("/api/models/999/activate", headers=AUTH).status_code == 404


def test_a_model_over_the_upload_limit_is_413(client: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from server.routes import models

    data = model_bytes(6)
    monkeypatch.setattr(models, "MAX_MODEL_BYTES", len(data) - 1)  # under the body limit
    refused = upload(client, data)
    assert refused.status_code == 413
    assert refused.json()["detail"] == (
        f"model file too large ({len(data)} bytes, at most {len(data) - 1})"
    )
    assert client.get("/api/models", headers=AUTH).json()["count"] == 0
    monkeypatch.setattr(models, "MAX_MODEL_BYTES", len(data))
    assert upload(client, data).status_code == 201


def test_controller_copy_is_content_addressed(dbsession: Session, tmp_path: Path) -> None:
    row = register_model(dbsession, model_bytes(5), name="net5")
    dbsession.commit()
    path = model_path(tmp_path, row)
    assert path.read_bytes() == model_bytes(5)
    assert path.name == f"{row.sha256}.phm"
    path.write_bytes(b"damaged")  # a damaged copy is rewritten, never trusted
    assert model_path(tmp_path, row).read_bytes() == model_bytes(5)
    assert model_from_bytes(path.read_bytes(), "copy").sha256 == row.sha256
    assert dbsession.get(ClassifierModel, row.id) is not None
