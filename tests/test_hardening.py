"""Bad input never gets a 500 (issue 15, failures 3-5): ids and offsets beyond int64, dates
at the calendar's edge, a model header nested 30,000 deep, bodies that are not UTF-8 JSON,
non-ASCII participant codes, `age: true`, absurd years, and admittance parameters outside the
station's safety bounds: each 422 naming what is wrong, nothing stored."""

from __future__ import annotations

import struct
from typing import Any

import test_api
from test_api import count, participant, protocol

from server.models import Participant, Protocol

app_client = test_api.app_client  # the in-process app, its fixture

HUGE = 2**63  # one past the largest integer the database holds


def test_ids_and_offsets_beyond_int64_are_422(app_client: Any) -> None:
    for method, path in [
        ("GET", f"/api/participants/{HUGE}"),
        ("GET", f"/api/participants?offset={HUGE}"),
        ("GET", f"/api/trials?session_id={HUGE}"),
        ("GET", f"/api/sessions?offset={HUGE}"),
        ("POST", f"/api/sessions/{HUGE * 10**3}/start"),
        ("POST", f"/api/trials/{HUGE}/arm"),
        ("POST", f"/api/trials/{HUGE}/labels/auto"),
        ("POST", f"/api/models/{HUGE}/activate"),
        ("GET", f"/api/export?format=csv&session={HUGE}"),
    ]:
        response = app_client.request(method, path)
        assert response.status_code == 422, (path, response.status_code, response.text)
    assert app_client.get(f"/api/participants/{2**31 - 1}").status_code == 404
    assert app_client.get(f"/api/participants/{HUGE - 1}").status_code in (404, 422)  # int32 ids


def test_dates_ages_and_codes_are_checked(app_client: Any) -> None:
    for body in [
        {"code": "TZ2", "consented_at": "9999-12-31T23:59:59-14:00"},
        {"code": "TZ3", "consented_at": "0001-01-01T00:00:00+14:00"},
        {"code": "Y342", "consented_at": "0342-01-28T16:24:34Z"},
        {"code": "Y2999", "consented_at": "2999-01-01T00:00:00Z"},
        {"code": "AGE", "age": True},
        {"code": "P\u00e9"},  # é
        {"code": "\u042001"},  # a Cyrillic Р
    ]:
        response = app_client.post("/api/participants", json=body)
        assert response.status_code == 422, (body, response.text)
    assert count(app_client.app.state.station.engine, Participant) == 0
    pid = participant(app_client)["id"]
    patch = app_client.patch(
        f"/api/participants/{pid}", json={"age": True, "consented_at": "0342-01-28T16:24:34Z"}
    )
    assert patch.status_code == 422 and "age" in patch.text
    ok = app_client.patch(f"/api/participants/{pid}", json={"age": 31, "code": "P-01.a_b"})
    assert ok.status_code == 200 and ok.json()["age"] == 31


def test_bodies_that_are_not_json_are_422(app_client: Any) -> None:
    headers = {"content-type": "application/json"}
    for raw in (b'{"code": "\xff\xfe"}', b"[" * 30_000 + b"]" * 30_000):
        response = app_client.post("/api/participants", content=raw, headers=headers)
        assert response.status_code == 422, response.text
        assert "malformed JSON" in response.json()["detail"]
    deep = b"[" * 30_000 + b"]" * 30_000
    model = b"PHRIMLP\0" + struct.pack("<II", 1, len(deep)) + deep
    upload = app_client.post(
        "/api/models", content=model, headers={"content-type": "application/octet-stream"}
    )
    assert upload.status_code == 422 and "nested too deep" in upload.json()["detail"]


def test_admittance_parameters_outside_the_safety_bounds_are_refused(app_client: Any) -> None:
    inline = {"name": "X", "controller": "ioac", "m": 10.0, "b": 200.0}
    for field, value in (("m", 1e308), ("b", 1e-300), ("m", 0.01), ("t_w_s", 60.0)):
        body = {"name": f"p-{field}-{value}", "conditions": [{**inline, field: value}]}
        response = app_client.post("/api/protocols", json={**body, "repetitions": 1, "seed": 1})
        assert response.status_code == 422, (field, value, response.text)
        assert response.json()["detail"].startswith(f"conditions[0].{field}: "), response.text
    assert count(app_client.app.state.station.engine, Protocol) == 0
    assert protocol(app_client, name="fine")["conditions"]  # the library is within the bounds
