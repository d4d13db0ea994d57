"""Issue 14 in a real browser, in one session of the console against a real `phrilab serve`
(controller, simulated robot and participant, time scale 4): no prompt page open -> warned
and arming asks; the source named in words; an aborted trial re-queued, the header and the
runner naming the same next slot; the complete dialog naming the missing slots; the prompt's
"Thank you" without a trial number, a new session's prompt clean; Review calling the aborted
trial incomplete; the export page without a literal "null"; the Events panel after a reload.

Screenshots land in artifacts/screenshots/ (trust-*.png)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from processes import start_session

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SHOTS = Path(__file__).resolve().parent.parent / "artifacts" / "screenshots"
VIEWPORT = {"width": 1366, "height": 768}


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SHOTS / f"trust-{name}.png"), full_page=True)


def wait_status(api: Any, trial_id: int, *statuses: str, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        trial = api.get(f"/api/trials/{trial_id}").json()
        if trial["status"] in statuses:
            return trial  # type: ignore[no-any-return]
        assert time.monotonic() < deadline, f"trial {trial_id} stayed {trial['status']}"
        time.sleep(0.05)


def test_the_operator_can_trust_the_station(
    browser: Any, serve_process: Any, tmp_path: Path
) -> None:
    from playwright.sync_api import expect

    station = serve_process(
        extra=["--sim-participant", "fast", "--time-scale", "4", "--no-realtime"]
    )
    api = station.client()
    session = start_session(api, ["C1", "C2"])
    first, second = sorted(session["trials"], key=lambda t: t["slot"])
    page = browser.new_context(viewport=VIEWPORT, accept_downloads=True).new_page()
    page.set_default_timeout(15_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{station.base_url}/?token={station.token}#/session")

    # No prompt page open: the runner says so, and arming asks first.
    expect(page.locator("#mirror-warn")).to_be_visible()
    expect(page.locator("#arm-source")).to_contain_text("default (simulation ground truth)")
    page.locator("#now-phase").click()
    page.keyboard.press("a")
    page.keyboard.press("a")
    expect(page.locator("#dialog")).to_contain_text("No prompt page is open")
    shot(page, "01-no-prompt-page")
    page.keyboard.press("Escape")
    assert api.get(f"/api/trials/{first['id']}").json()["status"] == "pending"

    prompt = browser.new_context(viewport=VIEWPORT).new_page()
    prompt.goto(station.base_url + "/prompt")
    prompt.wait_for_function("() => window.phrilabPrompt && window.phrilabPrompt.connected")
    expect(page.locator("#mirror-warn")).to_be_hidden()

    # Armed with the default source: the runner names it in words; aborted, it is re-queued.
    page.click("#arm")
    wait_status(api, first["id"], "running")
    expect(page.locator("#now-line")).to_contain_text("source: simulation ground truth")
    api.post(f"/api/trials/{first['id']}/abort", json={"reason": "drill slipped"})
    aborted = wait_status(api, first["id"], "aborted")
    assert aborted["subtask_source"] == "oracle" and aborted["run_index"] == 1
    assert aborted["incomplete_reason"].startswith("aborted: drill slipped")
    requeued = f"Next: trial 1 of 2 · {first['condition_name']} · attempt 2"
    expect(page.locator("#now-line")).to_contain_text(requeued)
    expect(page.locator("#trial-text")).to_contain_text("next: 1")
    shot(page, "02-requeued")

    # Review calls the aborted trial incomplete and gives no "reached the target" metrics.
    page.goto(f"{station.base_url}/#/review/{first['id']}")
    expect(page.locator("#rv-facts")).to_contain_text("INCOMPLETE: aborted: drill slipped")
    expect(page.locator("#rv-facts")).to_contain_text("source: simulation ground truth")
    expect(page.locator("#rv-metrics")).to_contain_text("never reached the target depth")
    shot(page, "03-review-incomplete")

    # Back on the session after a reload: the Events panel has the stored events; the
    # complete dialog names the slots without a valid trial.
    page.goto(f"{station.base_url}/#/session")
    page.reload()
    expect(page.locator("#event-log li").first).to_be_visible()
    expect(page.locator("#event-log")).to_contain_text("requeue")
    page.click("#s-complete")
    expect(page.locator("#dialog")).to_contain_text("No valid trial yet for slots 1, 2")
    shot(page, "04-complete-dialog")
    page.click("#dialog-confirm")
    expect(page.locator("#s-summary")).to_contain_text("completed")
    prompt.wait_for_function("() => window.phrilabPrompt.current.screen === 'complete'")
    expect(prompt.locator("#trial")).to_have_text("")
    shot(prompt, "05-prompt-thank-you")

    # A new session: its prompt starts clean (no "Trial 1 of 2 done" from the last one).
    api.post("/api/participants", json={"code": "P02", "consented_at": "2025-05-01T08:00:00Z"})
    made = api.post(
        "/api/sessions", json={"participant_code": "P02", "protocol_id": session["protocol_id"]}
    ).json()
    api.post(f"/api/sessions/{made['id']}/start").raise_for_status()
    prompt.wait_for_function("() => window.phrilabPrompt.current.screen === 'waiting'")
    assert "done" not in prompt.evaluate("window.phrilabPrompt.current.detail")
    shot(prompt, "06-prompt-new-session")

    # The export page: a zip has no digest, and no "null" stands in for it.
    page.goto(f"{station.base_url}/#/export")
    page.check('#ex-formats input[value="csv"]')
    with page.expect_download(timeout=60_000) as download:
        page.click("#ex-download")
    expect(page.locator("#ex-done")).to_contain_text(download.value.suggested_filename)
    assert "null" not in page.locator("#ex-last").inner_text()
    shot(page, "07-export")
    assert second["slot"] == 1 and not errors, errors
