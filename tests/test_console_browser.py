"""The operator console in a real browser (Debian's Chromium through Playwright) against a real
`phrilab serve` with its controller and the simulated robot and participant: a whole session
run from the console (participant, protocol, session, trials with the participant's prompt
page open beside it, abort and redo, review with a dragged onset marker, export), then the
sign-in, the e-stop key and its guard, and a lost connection that recovers by itself.

Screenshots of every page at 1366x768 land in artifacts/screenshots/ for a reviewer."""

from __future__ import annotations

import json
import signal
import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest
from processes import wait_for

from analysis.metrics import METRIC_KEYS

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SHOTS = Path(__file__).resolve().parent.parent / "artifacts" / "screenshots"
VIEWPORT = {"width": 1366, "height": 768}
TIME_SCALE = "2"
"""Simulation speed: a trial takes a few seconds (room to abort one while it runs)."""


@pytest.fixture
def station(serve_process: Any) -> Any:
    return serve_process(
        extra=["--sim-participant", "fast", "--time-scale", TIME_SCALE, "--no-realtime"]
    )


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")  # the sticky header stays on top of a full-page shot
    page.screenshot(path=str(SHOTS / f"console-{name}.png"), full_page=True)


class Console:
    """A console page plus what the test needs to check it: the API and the page's errors."""

    def __init__(self, page: Any, station: Any) -> None:
        self.page = page
        self.station = station
        self.api = station.client()
        self.errors: list[str] = []
        page.on("pageerror", lambda exc: self.errors.append(f"page error: {exc}"))

    def get(self, path: str) -> Any:
        response = self.api.get(path)
        assert response.status_code == 200, response.text
        return response.json()

    def key(self, key: str) -> None:
        self.page.keyboard.press(key)

    def expect(self, selector: str) -> Any:
        from playwright.sync_api import expect

        return expect(self.page.locator(selector))

    def toast(self, words: str, timeout_ms: int = 10_000) -> None:
        from playwright.sync_api import expect

        toasts = self.page.locator(f".toast:has-text({json.dumps(words)})")
        expect(toasts.last).to_be_visible(timeout=timeout_ms)

    def trials(self, session_id: int) -> list[dict[str, Any]]:
        return self.get(f"/api/sessions/{session_id}")["trials"]

    def wait_trial(self, trial_id: int, *statuses: str, timeout_s: float = 45.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            trial = self.get(f"/api/trials/{trial_id}")
            if trial["status"] in statuses:
                return trial
            assert time.monotonic() < deadline, f"trial {trial_id} stayed {trial['status']}"
            time.sleep(0.05)


def open_console(browser: Any, station: Any, path: str) -> Console:
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(15_000)
    console = Console(page, station)
    page.goto(station.base_url + path)
    return console


def test_a_whole_session_from_the_console(browser: Any, station: Any, tmp_path: Path) -> None:
    c = open_console(browser, station, f"/?token={station.token}#/station")
    page = c.page
    c.expect("#link-text").to_have_text("Connected")
    c.expect("#controller-text").to_contain_text("Running")
    assert "token" not in page.url  # taken once, then kept out of the address bar
    assert page.evaluate("sessionStorage.getItem('phrilab.operatorToken')") == station.token
    c.expect(".facts dd >> nth=0").to_have_text("running")
    shot(page, "01-station")

    # ------------------------------------------------------------------ participant
    c.key("2")
    c.expect("#participant-form").to_be_visible()
    page.fill("#p-code", "P01")
    page.check("#p-consent")
    page.fill("#p-age", "31")
    page.click("#p-save")
    c.expect('#participants-table tr[data-code="P01"]').to_be_visible()
    stored = c.get("/api/participants?code=P01")["data"]
    assert len(stored) == 1 and stored[0]["consented_at"] and stored[0]["age"] == 31
    page.click("#participant-new")
    page.fill("#p-code", "P01")
    page.click("#p-save")
    c.toast("already taken")  # the API's 409, in words, until dismissed
    page.click(".toast-error .toast-close")
    c.expect(".toast-error").to_have_count(0)
    page.click('#participants-table tr[data-code="P01"]')  # edit: the form holds the row
    c.expect("#p-code").to_have_value("P01")
    page.fill("#p-age", "32")
    page.click("#p-save")
    c.toast("Participant P01 saved")
    assert c.get("/api/participants?code=P01")["data"][0]["age"] == 32
    shot(page, "02-participants")

    # ------------------------------------------------------------------ protocol
    c.key("Escape")  # leave the code field: shortcuts work again
    c.key("3")
    c.expect('#conditions-table input[data-condition="C2"]').to_be_visible()
    c.expect("#conditions-table").to_contain_text("300 / 200 / 400")  # C2's b per subtask
    page.fill("#pr-name", "console study")
    page.check('#conditions-table input[data-condition="C1"]')
    page.check('#conditions-table input[data-condition="C2"]')
    page.fill("#pr-reps", "1")
    page.fill("#pr-seed", "7")
    c.expect("#pr-chosen").to_contain_text("C1, C2 × 1 = 2 trials")
    page.click("#pr-save")
    c.expect('#protocols-table tr[data-name="console study"]').to_be_visible()
    protocol = next(p for p in c.get("/api/protocols")["data"] if p["name"] == "console study")
    assert protocol["seed"] == 7 and protocol["repetitions"] == 1
    assert [x["name"] for x in protocol["conditions"]] == ["C1", "C2"]
    page.click("#pr-preview")
    c.expect("#pr-order li").to_have_count(2)
    preview = c.get(f"/api/protocols/{protocol['id']}/preview")["conditions_by_slot"]
    assert page.locator("#pr-order .chip").all_inner_texts() == preview
    shot(page, "03-protocols")

    # ------------------------------------------------------------------ session
    page.locator("body").click(position={"x": 5, "y": 300})
    c.key("4")
    c.expect("#session-form").to_be_visible()
    page.select_option("#s-participant", label="P01")
    page.select_option("#s-protocol", value=str(protocol["id"]))
    page.click("#s-create")
    c.expect("#s-start").to_be_visible()
    c.expect("#queue tr").to_have_count(2)
    page.click("#s-start")
    c.expect("#s-summary").to_contain_text("running")
    session = c.get("/api/sessions/active")
    first, second = sorted(session["trials"], key=lambda t: t["slot"])

    prompt_context = browser.new_context(viewport=VIEWPORT)
    prompt = prompt_context.new_page()
    prompt.goto(station.base_url + "/prompt")
    prompt.wait_for_function("() => window.phrilabPrompt && window.phrilabPrompt.connected")

    # A stray key cannot start a trial: A asks, Esc cancels, nothing is armed.
    page.locator("#now-phase").click()
    c.key("a")
    c.expect('#arm-confirm[data-active="1"]').to_contain_text("Arm trial 1 of 2")
    assert c.get(f"/api/trials/{first['id']}")["status"] == "pending"
    c.key("Escape")
    c.expect("#arm-confirm").not_to_have_attribute("data-active", "1")
    time.sleep(0.3)
    assert c.get(f"/api/trials/{first['id']}")["status"] == "pending"

    # A, then A again: armed. The prompt page goes START -> progress -> RETRACT.
    c.key("a")
    c.key("a")
    prompt.wait_for_function(
        "() => window.phrilabPrompt.applied.some(e => e.screen === 'progress')", timeout=30_000
    )
    shot(page, "04-session-trial-running")
    shot(prompt, "05-prompt-progress")
    prompt.wait_for_function(
        "() => window.phrilabPrompt.applied.some(e => e.screen === 'retract')", timeout=30_000
    )
    screens = prompt.evaluate("window.phrilabPrompt.applied.map(e => e.screen)")
    assert screens.index("start") < screens.index("progress") < screens.index("retract"), screens
    c.wait_trial(first["id"], "completed")
    c.expect(f'#queue tr[data-id="{first["id"]}"]').to_have_attribute("data-status", "completed")
    # The console mirrors what the participant's page shows now.
    shown = prompt.evaluate("window.phrilabPrompt.current.screen")
    c.expect("#mirror").to_have_attribute("data-screen", shown)

    # Abort the second trial while it runs, then redo it.
    c.expect("#arm").to_be_enabled()
    page.click("#arm")
    c.wait_trial(second["id"], "armed", "running", timeout_s=10)
    c.key("x")  # at once: the console finds the trial it is arming
    c.expect("#dialog").to_contain_text("Abort trial 2")
    c.key("Enter")
    aborted = c.wait_trial(second["id"], "aborted", timeout_s=10)
    assert aborted["attempt"] == 1
    c.expect(f'#queue tr[data-id="{second["id"]}"]').to_have_attribute("data-status", "aborted")
    c.key("d")
    c.expect("#dialog").to_contain_text("Redo trial 2")
    c.key("Enter")
    # The abort re-queued the slot already (two rows before the redo lands): the redo takes
    # that attempt and marks the aborted one invalid, so wait for the mark, not the rows.
    wait_for(
        lambda: c.get(f"/api/trials/{second['id']}")["invalid"], timeout_s=10, what="redo's mark"
    )
    c.expect('#queue tr[data-slot="1"]').to_have_count(2)
    attempts = [t for t in c.trials(session["id"]) if t["slot"] == 1]
    assert sorted((t["attempt"], t["status"]) for t in attempts) == [(1, "aborted"), (2, "pending")]
    assert next(t for t in attempts if t["attempt"] == 1)["invalid_reason"].startswith("redone")
    redo = next(t for t in attempts if t["attempt"] == 2)

    c.key("a")
    c.key("Enter")
    c.wait_trial(redo["id"], "completed")
    c.expect("#s-summary").to_contain_text("completed")  # every slot has a valid trial
    assert c.get(f"/api/sessions/{session['id']}")["status"] == "completed"
    c.expect("#mirror").to_have_attribute("data-screen", "complete")
    shot(page, "06-session-completed")

    # A note on the completed first trial.
    page.click(f'#queue tr[data-id="{first["id"]}"]')
    page.fill("#note", "participant paused mid-way")
    page.click("#save-note")
    c.toast("Note saved")
    assert c.get(f"/api/trials/{first['id']}")["notes"] == "participant paused mid-way"
    page.locator("#now-phase").click()
    c.key("i")
    c.expect("#dialog").to_contain_text("Mark trial 1 (C1) invalid?")
    page.keyboard.type("drill slipped")
    c.key("Enter")
    c.expect(f'#queue tr[data-id="{first["id"]}"] .mark.bad').to_be_visible()
    marked = c.get(f"/api/trials/{first['id']}")
    assert marked["invalid"] and marked["invalid_reason"] == "drill slipped"

    # ------------------------------------------------------------------ review
    page.locator("#now-phase").click()
    c.key("o")
    c.expect("#rv-title").to_contain_text("Trial 1")
    canvas = page.locator("#rv-plot")
    page.wait_for_function(
        "() => (document.getElementById('rv-plot').dataset.handles || '').includes('contact')"
    )
    c.expect("#rv-metrics tr").to_have_count(7)
    c.expect("#rv-metrics-note").to_contain_text("Contact truth")
    truth = c.get(f"/api/trials/{first['id']}/labels")["best"]["contact"]
    assert truth["source"] == "truth"
    handles = json.loads(canvas.get_attribute("data-handles") or "{}")
    box = canvas.bounding_box()
    assert box is not None
    x, y = box["x"] + handles["contact"], box["y"] + box["height"] * 0.3
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 40, y, steps=5)
    page.mouse.move(x + 80, y, steps=5)
    page.mouse.up()
    c.expect("#rv-contact-save").to_be_enabled()
    moved = float(page.input_value("#rv-contact-input"))
    c.key("Enter")  # the Save button has the focus after the drag
    c.toast("Contact onset saved")
    best = c.get(f"/api/trials/{first['id']}/labels")["best"]["contact"]
    assert best["source"] == "manual"
    assert best["onset_t_s"] > truth["onset_t_s"] + 0.01
    first_t = c.get(f"/api/trials/{first['id']}/labels")["t_first_s"]
    assert best["onset_t_s"] - first_t == pytest.approx(moved, abs=2e-3)
    c.expect("#rv-metrics-note").to_contain_text("Contact manual")
    metrics = c.get(f"/api/trials/{first['id']}/metrics")
    assert metrics["sources"]["contact"] == "manual"
    shown_s = page.locator('#rv-metrics tr[data-key="duration_driving_s"] td.num').inner_text()
    assert float(shown_s) == pytest.approx(metrics["metrics"]["duration_driving_s"], abs=1e-3)
    # The keyboard way: type the Driving onset, Enter saves it.
    driving = c.get(f"/api/trials/{first['id']}/labels")["best"]["driving"]["onset_t_s"]
    page.fill("#rv-driving-input", f"{driving - first_t + 0.02:.3f}")
    page.press("#rv-driving-input", "Enter")
    c.toast("Driving onset saved")
    best = c.get(f"/api/trials/{first['id']}/labels")["best"]["driving"]
    assert best["source"] == "manual"
    assert best["onset_t_s"] == pytest.approx(driving + 0.02, abs=1.5e-3)
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + 60)
    shot(page, "07-review")

    # ------------------------------------------------------------------ models and export
    c.key("Escape")
    c.key("6")
    c.expect("#models-missing, #models-empty, #models-table").to_be_visible()
    shot(page, "08-models")
    c.key("7")
    c.expect("#ex-sessions tr").to_have_count(1)
    with page.expect_download(timeout=60_000) as download:
        page.click("#ex-download")
    path = tmp_path / download.value.suggested_filename
    download.value.save_as(path)
    c.expect("#ex-done").to_contain_text(download.value.suggested_filename)
    with sqlite3.connect(path) as db:
        trials = db.execute("SELECT slot, attempt, status FROM trials ORDER BY slot, attempt")
        assert trials.fetchall() == [(0, 1, "completed"), (1, 1, "aborted"), (1, 2, "completed")]
        manual = db.execute(
            "SELECT subtask FROM labels WHERE source = 'manual' AND best ORDER BY subtask"
        ).fetchall()
        assert manual == [("contact",), ("driving",)]
        n_samples = db.execute("SELECT count(*) FROM samples").fetchone()[0]
        assert n_samples == sum(t["n_samples"] for t in c.trials(session["id"]))
    shot(page, "09-export")
    assert not c.errors, c.errors


def test_sign_in_estop_key_and_a_lost_connection(browser: Any, station: Any) -> None:
    c = open_console(browser, station, "/#/station")
    page = c.page
    c.expect("#signin").to_be_visible()  # no token yet: the console asks for one
    page.fill("#signin-token", "not-the-token")
    page.click("#signin-submit")
    c.expect("#signin-error").to_contain_text("invalid operator token")
    page.fill("#signin-token", station.token)
    page.click("#signin-submit")
    c.expect("#signin").to_be_hidden()
    c.expect("#link-text").to_have_text("Connected")
    c.expect("#safety-text").to_have_text("OK")
    c.key("t")  # tare, after a question
    c.expect("#dialog").to_contain_text("Tare the force sensors?")
    c.key("Enter")
    c.toast("Sensors tared")

    # Space in a text field types a space; it is no e-stop there.
    c.key("2")
    page.click("#p-code")
    page.keyboard.type("P 1")
    assert page.input_value("#p-code") == "P 1"
    time.sleep(0.5)
    assert not c.get("/api/controller")["status"]["safety"]["latched"]
    c.expect("#safety-text").to_have_text("OK")

    # Outside a text field, Space is the e-stop, on any page.
    c.key("Escape")
    c.key("1")
    c.key(" ")
    c.expect("#safety-text").to_have_text("E-STOP LATCHED")
    assert c.get("/api/controller")["status"]["safety"]["latched"] & 16
    c.expect("#estop-reset").to_be_visible()
    c.expect("body").to_have_attribute("data-estop", "latched")
    shot(page, "10-estop-latched")
    page.click("#estop-reset")
    c.expect("#dialog").to_contain_text("Reset the e-stop?")
    page.click("#dialog-confirm")
    c.expect("#safety-text").to_have_text("OK")
    assert not c.get("/api/controller")["status"]["safety"]["latched"]

    # The server goes away: shown at once, errors in words, and it recovers by itself.
    assert station.signal(signal.SIGINT) == 0
    c.expect("#lost").to_be_visible(timeout=8_000)
    c.expect("#link-text").to_contain_text("Lost")
    c.expect("#safety-text").to_have_text("unknown")  # old values are not shown as current
    page.click("#estop")
    c.toast("E-STOP FAILED")
    c.toast("did not answer")
    shot(page, "11-connection-lost")
    station.start()
    c.expect("#lost").to_be_hidden(timeout=60_000)
    c.expect("#link-text").to_have_text("Connected")
    c.toast("Connection to the station is back")
    c.expect("#controller-text").to_contain_text("Running", timeout=30_000)
    assert not c.errors, c.errors


# What the Review plot draws, read from the page: the uPlot charts (one per panel) with their
# series (uPlot's legend rows), and per canvas the pixels within 40 of a trace colour.
PLOT_STATE_JS = """(colors) => {
  const rgb = (hex) => [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
  const near = (d, i, [r, g, b]) =>
    Math.abs(d[i] - r) + Math.abs(d[i + 1] - g) + Math.abs(d[i + 2] - b) < 40;
  return {
    uplot: typeof uPlot === "function" && typeof uPlot.paths.stepped === "function",
    charts: [...document.querySelectorAll("#rv-plot .trace-panel")].map((panel) => {
      const canvas = panel.querySelector(".uplot canvas");
      const d = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
      const counts = colors.map(() => 0);
      for (let i = 0; i < d.length; i += 4) {
        colors.forEach((c, k) => { if (near(d, i, rgb(c))) counts[k] += 1; });
      }
      const labels = panel.querySelectorAll(".u-legend .u-series .u-label");
      return {
        title: panel.querySelector(".trace-legend strong").textContent,
        series: [...labels].map((e) => e.textContent),
        counts,
      };
    }),
  };
}"""
F_H, F_INT, DRIVING, CONTACT = "#1f6feb", "#2da44e", "#7b3fd1", "#d0461b"


def wait_handles(page: Any, condition: str) -> None:
    """Wait until `condition` (JS, on h: the plot's data-handles, px) holds."""
    page.wait_for_function(
        f"() => {{ const h = JSON.parse(document.getElementById('rv-plot').dataset.handles"
        f" || '{{}}'); return {condition}; }}"
    )


def test_review_plot_draws_zooms_and_moves_onsets(browser: Any, station: Any) -> None:
    api = station.client()
    consented = "2025-01-01T00:00:00Z"
    made = api.post("/api/participants", json={"code": "P07", "consented_at": consented})
    assert made.status_code == 201, made.text
    made = api.post("/api/protocols", json={"name": "plot", "conditions": ["C1"], "repetitions": 1})
    assert made.status_code == 201, made.text
    body = {"participant_code": "P07", "protocol_id": made.json()["id"]}
    session = api.post("/api/sessions", json=body).json()
    api.post(f"/api/sessions/{session['id']}/start").raise_for_status()
    trial_id = session["next_trial_id"]
    api.post(f"/api/trials/{trial_id}/arm").raise_for_status()
    c = open_console(browser, station, f"/?token={station.token}#/review/{trial_id}")
    c.wait_trial(trial_id, "completed")
    page = c.page
    page.reload()  # the trial as recorded, all of it
    wait_handles(page, "h.driving !== undefined && h.contact !== undefined")
    labels_url = f"/api/trials/{trial_id}/labels"
    first_t = c.get(labels_url)["t_first_s"]

    # Seven uPlot charts, each with the panel's series, and the traces and markers really drawn.
    state = page.evaluate(PLOT_STATE_JS, [F_H, F_INT, DRIVING, CONTACT])
    assert state["uplot"]
    charts = state["charts"]
    assert [ch["title"] for ch in charts] == [
        "Forces (N)",
        "Velocity (mm/s)",
        "Class probabilities",
        "Labels",
        "Damping b (N s/m)",
        "Order α",
        "Depth (mm)",
    ]
    assert charts[0]["series"] == ["F_h human", "F_int interaction"]
    assert charts[3]["series"] == ["truth", "processed", "raw"]
    assert [len(ch["series"]) for ch in charts] == [2, 2, 3, 3, 1, 1, 1]
    forces = charts[0]["counts"]
    assert forces[0] > 300 and forces[1] > 300, forces  # F_h and F_int traces
    assert all(ch["counts"][2] > 20 and ch["counts"][3] > 20 for ch in charts), charts  # markers

    plot = page.locator("#rv-plot")
    box = plot.bounding_box()
    assert box is not None

    def handles() -> dict[str, int]:
        return json.loads(plot.get_attribute("data-handles") or "{}")

    start = handles()
    # Pointing reads every signal under the pointer.
    page.mouse.move(box["x"] + (start["driving"] + start["contact"]) / 2, box["y"] + 60)
    c.expect("#rv-readout").to_contain_text("F_h")
    c.expect("#rv-readout").to_contain_text("depth")
    # The wheel zooms around the pointer (handles move apart), a drag pans, double-click: all.
    page.mouse.wheel(0, -300)
    wait_handles(page, f"h.contact - h.driving > {1.15 * (start['contact'] - start['driving'])}")
    zoomed = handles()
    x, y = box["x"] + (zoomed["driving"] + zoomed["contact"]) / 2, box["y"] + box["height"] * 0.5
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 60, y, steps=4)
    page.mouse.up()
    panned = handles()
    assert panned["driving"] - zoomed["driving"] == pytest.approx(60, abs=3)
    shot(page, "12-review-zoomed")
    page.mouse.dblclick(x, y)
    wait_handles(page, f"h.driving === {start['driving']} && h.contact === {start['contact']}")

    # Drag the Driving onset to the right, well past Contact: it stops one sample before it.
    contact_s = c.get(labels_url)["best"]["contact"]["onset_t_s"]
    x, y = box["x"] + start["driving"], box["y"] + box["height"] * 0.75
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(box["x"] + start["contact"] + 100, y, steps=8)
    page.mouse.up()
    c.expect("#rv-driving-save").to_be_enabled()
    c.expect("#rv-driving-save").to_be_focused()
    clamped = float(page.input_value("#rv-driving-input"))
    assert contact_s - 0.05 < clamped + first_t < contact_s
    assert handles()["driving"] <= handles()["contact"]
    page.click("#rv-driving-revert")
    c.expect("#rv-driving-save").to_be_disabled()
    assert handles() == start

    # Drag the Contact onset 50 px to the left and save it: a manual label where it was dropped.
    box = plot.bounding_box()  # the click on Revert scrolled the page
    assert box is not None
    x, y = box["x"] + start["contact"], box["y"] + box["height"] * 0.75
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x - 25, y, steps=4)
    page.mouse.move(x - 50, y, steps=4)
    page.mouse.up()
    moved = float(page.input_value("#rv-contact-input"))
    assert moved + first_t < contact_s - 0.01
    c.key("Enter")
    c.toast("Contact onset saved")
    best = c.get(labels_url)["best"]["contact"]
    assert best["source"] == "manual"
    assert best["onset_t_s"] - first_t == pytest.approx(moved, abs=2e-3)
    c.expect("#rv-contact-best").to_contain_text("manual")
    assert handles()["contact"] == pytest.approx(start["contact"] - 50, abs=3)
    page.evaluate("window.scrollTo(0, 0)")  # the focused Save button scrolled the page
    box = plot.bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + 60)  # after a drag, reading again
    c.expect("#rv-readout").to_contain_text("F_int")
    assert not c.errors, c.errors


# ---------------------------------------------------------------------------- results

RESULTS_TIME_SCALE = "8"
"""The Results test only needs finished sessions: trials run as fast as the recorder keeps up."""
ANALYSIS_MS = 120_000
"""Longest wait for an analysis: seconds of CPU, on a machine other jobs keep busy."""
# What the Results page shows, read from the page: per condition and metric the first number
# of the mean [CI] cell (display units), the figures drawn, the states the page went through.
RESULTS_STATE_JS = """() => {
  const cells = {};
  for (const td of document.querySelectorAll("#rs-summary td[data-metric]")) {
    const c = td.closest("tr").dataset.condition;
    (cells[c] = cells[c] || {})[td.dataset.metric] = td.querySelector(".mean-ci").textContent;
  }
  const figures = [...document.querySelectorAll("#rs-figures img")].map((img) => ({
    name: img.dataset.name, loaded: img.dataset.loaded === "1", width: img.naturalWidth,
  }));
  const anova = [...document.querySelectorAll("#rs-anova tbody tr")].map((tr) => ({
    metric: tr.dataset.metric, f: tr.children[2].textContent,
  }));
  return { cells, figures, anova, states: window.resultsStates || [] };
}"""
WATCH_STATES_JS = """() => {
  window.resultsStates = [];
  const page = document.getElementById("rs-page");
  new MutationObserver(() => window.resultsStates.push(page.dataset.state))
    .observe(page, { attributes: true, attributeFilter: ["data-state"] });
}"""


@pytest.fixture
def quick_station(serve_process: Any) -> Any:
    return serve_process(
        extra=["--sim-participant", "fast", "--time-scale", RESULTS_TIME_SCALE, "--no-realtime"]
    )


def run_session(api: Any, code: str, protocol_id: int, timeout_s: float = 120.0) -> int:
    """A whole session of `code` through the station's API: every trial armed and recorded by
    the controller with the simulated robot and participant; the session's id."""
    made = api.post("/api/participants", json={"code": code, "consented_at": "2025-01-01T00:00Z"})
    assert made.status_code == 201, made.text
    session = api.post("/api/sessions", json={"participant_code": code, "protocol_id": protocol_id})
    assert session.status_code == 201, session.text
    sid = session.json()["id"]
    api.post(f"/api/sessions/{sid}/start").raise_for_status()
    deadline = time.monotonic() + timeout_s
    while (now := api.get(f"/api/sessions/{sid}").json())["status"] != "completed":
        assert time.monotonic() < deadline, f"session {sid} stayed {now['status']}"
        if now["active_trial_id"] is None and now["next_trial_id"] is not None:
            api.post(f"/api/trials/{now['next_trial_id']}/arm").raise_for_status()
        time.sleep(0.05)
    assert all(t["status"] == "completed" for t in now["trials"]), now["trials"]
    return int(sid)


def significant(x: float, digits: int = 4) -> float:
    return float(f"{x:.{digits}g}")


def test_results_page_of_a_protocol_with_two_finished_sessions(
    browser: Any, quick_station: Any, tmp_path: Path
) -> None:
    api = quick_station.client()
    made = api.post(
        "/api/protocols",
        json={"name": "results study", "conditions": ["C1", "C2"], "repetitions": 1, "seed": 5},
    )
    assert made.status_code == 201, made.text
    pid = made.json()["id"]
    run_session(api, "R01", pid)

    c = open_console(browser, quick_station, f"/?token={quick_station.token}#/results/{pid}")
    page = c.page
    page.set_default_timeout(ANALYSIS_MS)
    c.expect("#rs-page").to_have_attribute("data-state", "ready", timeout=ANALYSIS_MS)
    c.expect("#rs-progress-line").to_contain_text("1 of 1 sessions completed · 2 of 2 slots valid")
    c.expect("#rs-notes").to_contain_text("no ANOVA: 1 participant(s)")  # one participant yet
    c.expect("#rs-anova-none").to_be_visible()
    first_revision = page.get_attribute("#rs-page", "data-revision")

    # The second session runs while the page is open: the page follows it by itself.
    page.evaluate(WATCH_STATES_JS)
    run_session(api, "R02", pid)
    # Just completed: the page says it computes, over the first session's numbers (stale).
    c.expect("#rs-page").to_have_attribute("data-state", "computing", timeout=20_000)
    c.expect("#rs-page").to_have_attribute("data-stale", "1")
    c.expect("#rs-stale").to_contain_text("before the latest changes")
    shot(page, "13-results-computing")
    c.expect("#rs-progress-line").to_contain_text(
        "2 of 2 sessions completed · 4 of 4 slots valid", timeout=ANALYSIS_MS
    )
    c.expect("#rs-page").to_have_attribute("data-state", "ready", timeout=ANALYSIS_MS)
    assert page.get_attribute("#rs-page", "data-revision") != first_revision
    results = c.get(f"/api/protocols/{pid}/results")
    assert results["state"] == "ready" and not results["stale"]
    a = results["analysis"]
    c.expect("#rs-status").to_contain_text("Computed")
    c.expect("#rs-status").to_contain_text("2 sessions, 4 attempts")
    page.wait_for_function(
        "n => document.querySelectorAll('#rs-figures img[data-loaded=\"1\"]').length === n",
        arg=len(a["figures"]),
    )
    shown = page.evaluate(RESULTS_STATE_JS)
    assert {"computing", "waiting"} & set(shown["states"]), shown["states"]

    # The figures: every one the analysis drew, decoded by the browser.
    assert [f["name"] for f in shown["figures"]] == [f["name"] for f in a["figures"]]
    assert len(shown["figures"]) == 6
    assert all(f["loaded"] and f["width"] > 300 for f in shown["figures"]), shown["figures"]

    # The table: each condition's population mean of the paper's four metrics as the API has it.
    scale = {m["key"]: m["display_scale"] for m in a["metrics"]}
    paper = [m["key"] for m in a["metrics"] if m["paper"]]
    assert sorted(shown["cells"]) == ["C1", "C2"]
    for row in a["condition_summary"]:
        if row["metric"] not in paper:
            continue
        text = shown["cells"][row["condition"]][row["metric"]]
        mean, _, ci = text.partition(" [")
        assert float(mean) == significant(row["mean"] * scale[row["metric"]]), (row, text)
        low, high = (float(x) for x in ci.rstrip("]").split(", "))
        assert low == significant(row["ci_low"] * scale[row["metric"]])
        assert high == significant(row["ci_high"] * scale[row["metric"]])
    # The ANOVA: two participants with both conditions, every metric.
    assert a["anova_participants"] == ["R01", "R02"]
    assert len(shown["anova"]) == len(a["anova"]) == len(METRIC_KEYS)
    f_by_metric = {r["metric"]: r["f"] for r in a["anova"]}
    for r in shown["anova"]:
        assert float(r["f"]) == significant(f_by_metric[r["metric"]]), r
    balance = page.locator("#rs-balance tbody tr").all_inner_texts()
    assert len(balance) == 2 and sum(a["order_balance"]["1"].values()) == 2
    page.evaluate("window.scrollTo(0, 0)")
    shot(page, "14-results")

    # Download report: the same analysis as one HTML file.
    with page.expect_download(timeout=60_000) as download:
        page.click("#rs-download")
    name = download.value.suggested_filename
    assert name.startswith("phrilab-results-results-study-") and name.endswith(".html")
    path = tmp_path / name
    download.value.save_as(path)
    report = path.read_text(encoding="utf-8")
    assert "Study report: results study" in report
    assert report.count("data:image/png;base64,") == len(a["figures"])
    c.toast("Report saved")
    assert not c.errors, c.errors
