"""A protocol's Results through the API (server.results, server/routes/results.py) against
the app (TestClient), on SQLite and PostgreSQL, with a simulated study imported into the
database: the same numbers as `analyze_source` on the database, figures and report as files,
the cache kept until the data change, a stale analysis shown while the new one computes, a
failing analysis in words, the wait for a running trial, and the operator token."""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from analysis.metrics import METRIC_KEYS
from server.priority import BACKGROUND_NICE, background_cpu

TOKEN = "results-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FIGURES = {
    "sample_trial",
    "time_normalised",
    "metric_bars",
    "spectra",
    "passivity",
    "stability_map",
}


@pytest.fixture
def app_client(engine: Any, db_url: str, tmp_path: Path) -> Iterator[Any]:
    with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions

    settings = get_settings(
        data_dir=tmp_path / "data", database_url=db_url, operator_token=TOKEN, station="unit"
    )
    app = create_app(settings, ServerOptions(controller=False, liveview=False))
    with TestClient(app, raise_server_exceptions=False) as client:
        client.headers.update(AUTH)
        yield client


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from study_fixtures import tiny_study

    return tiny_study(tmp_path_factory.mktemp("results-study"))


def imported(engine: Any, study: Path) -> int:
    from server.importer import import_study

    return import_study(engine, study).protocol_id


def wait_results(client: Any, protocol_id: int, *states: str, timeout_s: float = 180) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        response = client.get(f"/api/protocols/{protocol_id}/results")
        assert response.status_code == 200, response.text
        body = response.json()
        if body["state"] in states:
            return body
        assert time.monotonic() < deadline, f"results stayed {body['state']}: {body['detail']}"
        time.sleep(0.2)


def library_analysis(engine: Any, protocol_id: int) -> Any:
    """What `phrilab analyze DB --protocol ID` computes (its numbers; no figures)."""
    from analysis.analyze import analyze_source
    from analysis.studysource import DatabaseSource

    with Session(engine) as db:
        return analyze_source(DatabaseSource.from_session(db, protocol=protocol_id), figures=False)


@pytest.mark.slow
def test_results_are_the_analysis_of_the_database_and_follow_its_changes(
    app_client: Any, engine: Any, study: Path
) -> None:
    from server.models import SampleChunk, Trial

    client = app_client
    pid = imported(engine, study)
    url = f"/api/protocols/{pid}/results"
    first = client.get(url).json()
    assert first["state"] == "computing" and first["analysis"] is None, first
    assert first["computing"] is not None and first["computed_at"] is None

    ready = wait_results(client, pid, "ready")
    assert ready["detail"] == "up to date" and not ready["stale"]
    assert ready["computed_revision"] == ready["revision"] and ready["compute_s"] > 0
    a = ready["analysis"]
    expected = library_analysis(engine, pid)
    assert a["document"] == expected.document
    assert a["condition_summary"] == expected.condition_summary
    assert [{**r, "significant": bool(r["significant"])} for r in expected.pairwise] == a[
        "pairwise"
    ]
    assert a["anova"] == expected.anova and len(a["anova"]) == len(METRIC_KEYS)
    assert a["sessions"] == expected.progress and a["n_sessions_completed"] == 2
    assert all(s["valid_slots"] == s["slots"] == 2 for s in a["sessions"])
    assert a["order_balance"] == expected.order_balance
    assert sum(n for by in a["order_balance"].values() for n in by.values()) == 4
    assert a["conditions"] == ["C1", "C2"] and a["reference"] == "C1"
    assert [m["key"] for m in a["metrics"] if m["paper"]] == [
        "mean_f_h_driving_n",
        "mean_v_driving_mps",
        "effort_driving_j",
        "peak_osc_amplitude_contact_mps",
    ]
    velocity = next(m for m in a["metrics"] if m["key"] == "mean_v_driving_mps")
    assert velocity["unit"] == "m/s" and velocity["display_unit"] == "mm/s"
    assert velocity["display_scale"] == 1000.0

    # Every figure as PNG and SVG, with their content types.
    assert {f["name"] for f in a["figures"]} == FIGURES
    for f in a["figures"]:
        png = client.get(f["png_url"])
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content.startswith(b"\x89PNG\r\n\x1a\n")
        svg = client.get(f["svg_url"])
        assert svg.status_code == 200 and svg.headers["content-type"] == "image/svg+xml"
        assert b"<svg" in svg.content[:2000]
    missing = client.get(f"{url}/figures/nope.png")
    assert missing.status_code == 404 and "no figure 'nope'" in missing.json()["detail"]
    assert "metric_bars" in missing.json()["detail"]
    gif = client.get(f"{url}/figures/metric_bars.gif")
    assert gif.status_code == 422 and "fmt" in gif.json()["detail"]

    # The report as a download.
    report = client.get(f"{url}/report")
    assert report.status_code == 200, report.text
    assert report.headers["content-type"] == "text/html; charset=utf-8"
    disposition = report.headers["content-disposition"]
    assert disposition.startswith('attachment; filename="phrilab-results-SIM-paper-testing')
    assert disposition.endswith('.html"')
    assert "Study report: SIM paper-testing" in report.text
    assert report.text.count("data:image/png;base64,") == len(FIGURES)

    # Unchanged data: the cached analysis, not computed again.
    again = client.get(url).json()
    assert again["state"] == "ready" and again["computed_at"] == ready["computed_at"]
    assert again["revision"] == ready["revision"]

    # A trial marked invalid changes the data: the old analysis is shown, stale, meanwhile.
    trial_id = expected.rows[0]["trial_id"]
    marked = client.patch(
        f"/api/trials/{trial_id}", json={"invalid": True, "invalid_reason": "drill slipped"}
    )
    assert marked.status_code == 200, marked.text
    stale = client.get(url).json()
    assert stale["revision"] != ready["revision"]
    assert stale["state"] == "computing" and stale["stale"]
    assert stale["analysis"]["n_valid"] == 4
    assert stale["computed_revision"] == ready["revision"]
    fresh = wait_results(client, pid, "ready")
    assert fresh["computed_revision"] == stale["revision"] and not fresh["stale"]
    b = fresh["analysis"]
    assert b["n_valid"] == 3
    assert [e["reason"] for e in b["excluded"]] == ["marked invalid: drill slipped"]
    condition = expected.rows[0]["condition"]
    assert b["document"]["conditions"][condition]["n_trials"] == 1
    assert b["document"] == library_analysis(engine, pid).document
    assert any("dropped from the ANOVA" in n for n in b["notes"])

    # An analysis that fails (a damaged sample chunk) says why; the last good one stays.
    with Session(engine) as db:
        other = db.scalar(select(Trial.id).where(Trial.id != trial_id).order_by(Trial.id))
        assert other is not None
        db.execute(
            update(SampleChunk)
            .where(SampleChunk.trial_id == other)
            .values(data=b"not a sample chunk at all")
        )
        db.commit()
    noted = client.patch(f"/api/trials/{other}", json={"notes": "chunk damaged on purpose"})
    assert noted.status_code == 200, noted.text
    failed = wait_results(client, pid, "failed")
    assert "sample chunk" in failed["error"] and failed["detail"] == failed["error"]
    assert failed["stale"] and failed["analysis"]["n_valid"] == 3
    assert client.get(f"{url}/report").status_code == 200  # the last good one


@pytest.mark.slow
def test_the_analysis_waits_for_a_running_trial_and_is_interrupted_by_one(
    engine: Any, study: Path
) -> None:
    from server.db import make_sessionmaker
    from server.results import WAIT_TRIAL, StudyResults

    pid = imported(engine, study)
    running = [True]
    results = StudyResults(make_sessionmaker(engine), busy=lambda: running[0])
    waiting = results.status(pid)
    assert waiting.state == "waiting" and waiting.detail == WAIT_TRIAL
    assert waiting.computing is None and waiting.analysis is None
    assert not [t for t in threading.enumerate() if t.name.startswith("results-")]

    # A trial armed while it runs: it stops at its next trial and waits again.
    calls: list[int] = []

    def armed_after_start() -> bool:
        calls.append(1)
        return len(calls) > 1  # free when it starts, busy at its first trial

    results.busy = armed_after_start
    assert results.status(pid).state == "computing"
    deadline = time.monotonic() + 60
    while (status := results.status(pid)).state == "computing":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert status.state == "waiting" and status.detail == WAIT_TRIAL and status.analysis is None

    results.busy = lambda: False
    assert results.status(pid).state == "computing"
    deadline = time.monotonic() + 180
    while (status := results.status(pid)).state != "ready":
        assert status.state == "computing", status.detail
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert status.analysis is not None and status.analysis.n_valid == 4
    analysis, computed_at, name = results.computed(pid)
    assert name.startswith("SIM paper-testing") and set(analysis.figures) == FIGURES
    assert computed_at == status.computed_at


def test_a_protocol_without_sessions_has_no_results_yet(app_client: Any) -> None:
    made = app_client.post("/api/protocols", json={"name": "fresh", "conditions": ["C1", "C2"]})
    assert made.status_code == 201, made.text
    pid = made.json()["id"]
    body = app_client.get(f"/api/protocols/{pid}/results").json()
    assert body["state"] == "empty" and body["detail"] == "no session of this protocol yet"
    assert body["analysis"] is None and body["computing"] is None
    for path in ("report", "figures/metric_bars.png"):
        response = app_client.get(f"/api/protocols/{pid}/results/{path}")
        assert response.status_code == 409, response.text
        assert "not computed yet" in response.json()["detail"]
    unknown = app_client.get("/api/protocols/999/results")
    assert unknown.status_code == 404 and unknown.json()["detail"] == "no protocol with id 999"


def test_every_results_route_needs_the_operator_token(app_client: Any) -> None:
    made = app_client.post("/api/protocols", json={"name": "guarded", "conditions": ["C1"]})
    pid = made.json()["id"]
    for path in ("", "/report", "/figures/metric_bars.svg"):
        for headers in ({"Authorization": ""}, {"Authorization": "Bearer wrong"}):
            response = app_client.get(f"/api/protocols/{pid}/results{path}", headers=headers)
            assert response.status_code == 401, (path, response.text)
            assert "token" in response.json()["detail"]


def test_the_analysis_thread_runs_at_the_lowest_priority_and_only_it() -> None:
    import os

    seen: dict[str, Any] = {}

    def worker() -> None:
        seen["granted"] = background_cpu()
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        seen["policy"] = os.sched_getscheduler(0)

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen["granted"] == f"SCHED_OTHER nice {BACKGROUND_NICE}"
    assert seen["nice"] == BACKGROUND_NICE and seen["policy"] == os.SCHED_OTHER
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before
