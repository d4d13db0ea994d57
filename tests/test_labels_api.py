"""The labels and metrics API (server/routes/labels.py) on SQLite and PostgreSQL, against a
tiny simulated study imported with server.importer: truth labels as imported, manual onsets
(validated, preferred, deletable), auto suggestions, and the paper's metrics from the best
onsets, checked against the metrics of the simulator's own per-sample truth column."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, delete, func, select
from sqlalchemy.orm import Session
from study_fixtures import tiny_study

from analysis.metrics import signals_from_records, signals_metrics
from controller.wire import TrialPhase
from server.importer import import_study
from server.models import Label, LabelSource, Subtask, Trial, TrialStatus
from server.samples import append_samples, load_samples

with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

TOKEN = "labels-test-token"


@pytest.fixture(scope="session")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_study(tmp_path_factory.mktemp("study"))


@dataclass
class Station:
    client: TestClient
    engine: Engine
    trial_ids: list[int]

    def records(self, trial_id: int) -> np.ndarray:
        with Session(self.engine) as db:
            return load_samples(db, trial_id)

    def labels(self, trial_id: int) -> list[Label]:
        with Session(self.engine) as db:
            return list(db.scalars(select(Label).where(Label.trial_id == trial_id)))


@pytest.fixture
def station(engine: Engine, db_url: str, study: Path, tmp_path: Path) -> Iterator[Station]:
    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    result = import_study(engine, study)
    settings = get_settings(
        data_dir=tmp_path / "data", database_url=db_url, operator_token=TOKEN, station="unit"
    )
    app = create_app(settings, ServerOptions(controller=False))
    with TestClient(app, raise_server_exceptions=False) as client:
        client.headers.update({"Authorization": f"Bearer {TOKEN}"})
        yield Station(client, engine, list(result.trial_ids))


def ok(response: Any, code: int = 200) -> Any:
    assert response.status_code == code, response.text
    return response.json()


def refused(response: Any, code: int, *words: str) -> str:
    assert response.status_code == code, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, str) and detail
    for word in words:
        assert word in detail, detail
    return detail


def completed(st: Station) -> int:
    """A trial of the study that reached the target (every simulated trial here does)."""
    for trial_id in st.trial_ids:
        if (st.records(trial_id)["phase"] >= TrialPhase.TARGET).any():
            return trial_id
    raise AssertionError("no trial of the tiny study reached the target")


# ---------------------------------------------------------------------------- reading


def test_imported_truth_labels_are_listed_and_best(station: Station) -> None:
    trial_id = completed(station)
    rec = station.records(trial_id)
    body = ok(station.client.get(f"/api/trials/{trial_id}/labels"))
    assert body["trial_id"] == trial_id
    assert body["t_first_s"] == pytest.approx(float(rec["t_s"][0]))
    assert body["t_last_s"] == pytest.approx(float(rec["t_s"][-1]))
    assert {label["source"] for label in body["labels"]} == {"truth"}
    assert set(body["best"]) == {"driving", "contact"}
    # The truth column the simulator wrote per sample starts Driving and Contact there.
    for subtask, code in (("driving", 1), ("contact", 2)):
        first = int(np.flatnonzero(rec["truth"] == code)[0])
        assert body["best"][subtask]["onset_seq"] == int(rec["seq"][first])
    refused(station.client.get("/api/trials/999999/labels"), 404, "no trial")


def test_metrics_from_truth_labels_match_the_per_sample_truth(station: Station) -> None:
    for trial_id in station.trial_ids:
        rec = station.records(trial_id)
        if not (rec["phase"] >= TrialPhase.TARGET).any():
            continue
        body = ok(station.client.get(f"/api/trials/{trial_id}/metrics"))
        oracle = signals_metrics(signals_from_records(rec)).to_dict()
        assert body["sources"] == {"driving": "truth", "contact": "truth"}
        assert set(body["metrics"]) == set(oracle)
        for key, value in oracle.items():
            assert body["metrics"][key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        target = int(np.flatnonzero(rec["phase"] >= TrialPhase.TARGET)[0])
        assert body["onsets"]["target"] == pytest.approx(float(rec["t_s"][target]))
        assert body["n_samples"] == target
        assert body["units"]["duration_contact_s"] == "s"


# ---------------------------------------------------------------------------- manual labels


def test_a_manual_onset_is_stored_preferred_and_changes_the_metrics(station: Station) -> None:
    trial_id = completed(station)
    rec = station.records(trial_id)
    t = rec["t_s"]
    before = ok(station.client.get(f"/api/trials/{trial_id}/metrics"))
    new_contact_s = before["onsets"]["contact"] + 0.05
    body = ok(
        station.client.post(
            f"/api/trials/{trial_id}/labels",
            json={"subtask": "contact", "onset_t_s": new_contact_s, "author": "AB", "note": "x"},
        ),
        201,
    )
    best = body["best"]["contact"]
    assert best["source"] == "manual" and best["author"] == "AB"
    assert best["onset_t_s"] == pytest.approx(new_contact_s)
    i_contact = int(np.searchsorted(t, new_contact_s))
    assert best["onset_seq"] == int(rec["seq"][i_contact])
    stored = [x for x in station.labels(trial_id) if x.source is LabelSource.MANUAL]
    assert len(stored) == 1 and stored[0].subtask is Subtask.CONTACT
    assert body["best"]["driving"]["source"] == "truth"  # the other subtask is untouched

    after = ok(station.client.get(f"/api/trials/{trial_id}/metrics"))
    assert after["sources"] == {"driving": "truth", "contact": "manual"}
    i_driving = int(np.searchsorted(rec["seq"], body["best"]["driving"]["onset_seq"]))
    i_target = int(np.flatnonzero(rec["phase"] >= TrialPhase.TARGET)[0])
    m = after["metrics"]
    # Driving = [driving onset, contact onset), Contact = [contact onset, target): times only.
    assert m["duration_driving_s"] == pytest.approx(float(t[i_contact] - t[i_driving]))
    hold = np.append(np.diff(t), np.diff(t)[-1])
    assert m["duration_contact_s"] == pytest.approx(float(hold[i_contact:i_target].sum()))
    w = hold[i_driving:i_contact]
    mean_f_h = float(np.dot(rec["f_h_n"][i_driving:i_contact], w) / w.sum())
    assert m["mean_f_h_driving_n"] == pytest.approx(mean_f_h)
    assert m["duration_driving_s"] > before["metrics"]["duration_driving_s"]

    # Deleting the manual label falls back to the truth, and the metrics with it.
    label_id = best["id"]
    back = ok(station.client.delete(f"/api/trials/{trial_id}/labels/{label_id}"))
    assert back["best"]["contact"]["source"] == "truth"
    assert all(x["id"] != label_id for x in back["labels"])
    again = ok(station.client.get(f"/api/trials/{trial_id}/metrics"))
    assert again["metrics"] == before["metrics"]


def test_bad_manual_onsets_are_refused_with_a_reason(station: Station) -> None:
    trial_id = completed(station)
    rec = station.records(trial_id)
    url = f"/api/trials/{trial_id}/labels"
    t0, t1 = float(rec["t_s"][0]), float(rec["t_s"][-1])
    post = station.client.post
    refused(post(url, json={"subtask": "contact", "onset_t_s": t1 + 1.0}), 422, "outside")
    refused(post(url, json={"subtask": "driving", "onset_t_s": t0 - 0.5}), 422, "outside")
    refused(post(url, json={"subtask": "idle", "onset_t_s": t0}), 422, "subtask")
    refused(post(url, json={"subtask": "driving"}), 422, "onset_t_s")
    refused(post(url, json={"subtask": "driving", "onset_t_s": t0, "who": "x"}), 422, "who")
    refused(
        post(
            url,
            content=b'{"subtask": "driving", "onset_t_s": NaN}',
            headers={"Content-Type": "application/json"},
        ),
        422,
        "onset_t_s",
    )
    labels = ok(station.client.get(url))["best"]
    contact_s, driving_s = labels["contact"]["onset_t_s"], labels["driving"]["onset_t_s"]
    refused(
        post(url, json={"subtask": "driving", "onset_t_s": contact_s + 0.01}),
        422,
        "Contact onset first",
    )
    refused(
        post(url, json={"subtask": "contact", "onset_t_s": driving_s - 0.01}),
        422,
        "Driving onset first",
    )
    refused(
        post("/api/trials/999999/labels", json={"subtask": "driving", "onset_t_s": 1.0}),
        404,
        "no trial",
    )
    assert not [x for x in station.labels(trial_id) if x.source is LabelSource.MANUAL]


def test_only_manual_labels_of_the_trial_can_be_deleted(station: Station) -> None:
    trial_id, other_id = station.trial_ids[:2]
    truth = station.labels(trial_id)[0]
    refused(station.client.delete(f"/api/trials/{trial_id}/labels/{truth.id}"), 409, "manual")
    other = station.labels(other_id)[0]
    refused(station.client.delete(f"/api/trials/{trial_id}/labels/{other.id}"), 404, "no label")
    refused(station.client.delete(f"/api/trials/{trial_id}/labels/999999"), 404, "no label")
    assert len(station.labels(trial_id)) == 2


# ---------------------------------------------------------------------------- auto labels


def test_auto_onsets_are_stored_replaced_and_used_without_better_labels(station: Station) -> None:
    trial_id = completed(station)
    rec = station.records(trial_id)
    url = f"/api/trials/{trial_id}/labels/auto"
    first = ok(station.client.post(url))
    assert first["replaced"] == 0
    assert {x["subtask"] for x in first["created"]} == {"driving", "contact"}
    assert all(x["source"] == "auto" for x in first["created"])
    # The suggestions land near the truth the simulator wrote (docs: tens of ms).
    for subtask, code in (("driving", 1), ("contact", 2)):
        true_s = float(rec["t_s"][np.flatnonzero(rec["truth"] == code)[0]])
        assert abs(first["suggested"][subtask] - true_s) < 0.25, subtask
    assert first["labels"]["best"]["driving"]["source"] == "truth"  # truth beats auto

    second = ok(station.client.post(url))
    assert second["replaced"] == 2
    autos = [x for x in station.labels(trial_id) if x.source is LabelSource.AUTO]
    assert len(autos) == 2

    with Session(station.engine) as db, db.begin():
        db.execute(
            delete(Label).where(Label.trial_id == trial_id, Label.source == LabelSource.TRUTH)
        )
    metrics = ok(station.client.get(f"/api/trials/{trial_id}/metrics"))
    assert metrics["sources"] == {"driving": "auto", "contact": "auto"}
    assert metrics["onsets"]["driving"] == pytest.approx(second["suggested"]["driving"])
    assert all(math.isfinite(v) for v in metrics["metrics"].values())


# ---------------------------------------------------------------------------- refusals


def _new_trial(st: Station, records: np.ndarray | None) -> int:
    """A fresh completed attempt of the first trial's slot, holding `records` (or none)."""
    with Session(st.engine) as db, db.begin():
        source = db.get(Trial, st.trial_ids[0])
        assert source is not None
        attempt = db.scalar(
            select(func.max(Trial.attempt)).where(
                Trial.session_id == source.session_id, Trial.slot == source.slot
            )
        )
        trial = Trial(
            session_id=source.session_id,
            slot=source.slot,
            attempt=(attempt or 1) + 1,
            condition_name=source.condition_name,
            condition=source.condition,
            status=TrialStatus.ABORTED,
            target_depth_m=source.target_depth_m,
            simulated=True,
        )
        db.add(trial)
        db.flush()
        if records is not None:
            append_samples(db, trial.id, records)
        return trial.id


def test_metrics_and_labels_refuse_what_cannot_be_computed(station: Station) -> None:
    rec = station.records(completed(station))
    empty = _new_trial(station, None)
    for method, path in [
        ("post", f"/api/trials/{empty}/labels/auto"),
        ("get", f"/api/trials/{empty}/metrics"),
    ]:
        refused(station.client.request(method, path), 409, "no recorded samples")
    refused(
        station.client.post(
            f"/api/trials/{empty}/labels", json={"subtask": "driving", "onset_t_s": 1.0}
        ),
        409,
    )
    assert ok(station.client.get(f"/api/trials/{empty}/labels"))["t_first_s"] is None

    # Stopped before the target: labels work, the metrics say why they cannot.
    short = rec[rec["phase"] < TrialPhase.TARGET][: int(np.flatnonzero(rec["truth"] == 2)[0]) + 50]
    stopped = _new_trial(station, short)
    # Not reaching the target comes first: no label can make its metrics complete.
    refused(station.client.get(f"/api/trials/{stopped}/metrics"), 409, "never reached the target")
    t_mid = float(short["t_s"][len(short) // 2])
    for subtask, onset_s in (("driving", t_mid), ("contact", t_mid + 0.02)):
        body = {"subtask": subtask, "onset_t_s": onset_s}
        ok(station.client.post(f"/api/trials/{stopped}/labels", json=body), 201)
    refused(station.client.get(f"/api/trials/{stopped}/metrics"), 409, "target depth")
    refused(station.client.get("/api/trials/999999/metrics"), 404, "no trial")


def test_the_labels_api_needs_the_token(station: Station) -> None:
    trial_id = station.trial_ids[0]
    anonymous = {"Authorization": ""}
    for method, path in [
        ("get", f"/api/trials/{trial_id}/labels"),
        ("post", f"/api/trials/{trial_id}/labels"),
        ("delete", f"/api/trials/{trial_id}/labels/1"),
        ("post", f"/api/trials/{trial_id}/labels/auto"),
        ("get", f"/api/trials/{trial_id}/metrics"),
    ]:
        refused(station.client.request(method, path, headers=anonymous), 401, "token")
