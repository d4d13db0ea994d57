"""The live view in a real browser: Debian's Chromium through Playwright opens it before the
controller starts (offline, empty plots), then a controller process runs a trial; the plot
data arrives in the page's uPlot charts (read through viser's own test points), the x axes
follow it, the canvases change, the panel shows the trial; a screenshot goes to
artifacts/screenshots/liveview.png."""

from __future__ import annotations

import contextlib
import re
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from processes import controller_process, wait_for
from test_liveview import C3

from controller.channel import ChannelClient
from phrilab.browser import launch
from server.liveview import PLOTS, LiveView

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SCREENSHOT = Path(__file__).resolve().parents[1] / "artifacts" / "screenshots" / "liveview.png"

# Per chart in the page: its series labels, point count, oldest and newest x, x-axis range,
# each series' max and min.
_CHARTS_JS = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(({chart}) => ({
    labels: chart.series.map(s => s.label),
    n: chart.data[0].length,
    first_x: chart.data[0][0],
    last_x: chart.data[0].length ? chart.data[0][chart.data[0].length - 1] : null,
    scale_x: [chart.scales.x.min, chart.scales.x.max],
    max: chart.data.slice(1).map(d => d.reduce((m, v) => (v > m ? v : m), -Infinity)),
    min: chart.data.slice(1).map(d => d.reduce((m, v) => (v < m ? v : m), Infinity)),
}))"""


# Frames the page paints per second over 2 s (software rendering on a loaded machine).
_FPS_JS = """() => new Promise(done => {
    let n = 0; const t0 = performance.now();
    const frame = () => { n++; if (performance.now() - t0 < 2000) requestAnimationFrame(frame);
        else done(n * 1000 / (performance.now() - t0)); };
    requestAnimationFrame(frame);
})"""


def charts(page: Any) -> dict[str, dict[str, Any]]:
    """The page's charts keyed by their first data series' label."""
    return {c["labels"][1]: c for c in page.evaluate(_CHARTS_JS)}


def stable_x(page: Any) -> bool:
    """The newest time of every chart is the same twice, 0.3 s apart."""
    first = {k: c["last_x"] for k, c in charts(page).items()}
    time.sleep(0.3)
    return first == {k: c["last_x"] for k, c in charts(page).items()}


def test_live_view_in_chromium(tmp_path: Path) -> None:
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed")
    sync_api = pytest.importorskip("playwright.sync_api")
    data = tmp_path / "data"
    # The page opens before the controller starts: offline, empty plots, then the trial.
    with LiveView(data, port=0) as live, sync_api.sync_playwright() as pw:
        browser = launch(pw)
        try:
            page = browser.new_page(viewport={"width": 1366, "height": 768})
            page.goto(live.url)
            page.wait_for_function(
                "() => Object.keys(window.__viserTestpoints?.uplots ?? {}).length === 5",
                timeout=20_000,
            )
            wait_for(lambda: live.stats()["clients"] == 1, 10.0, "the page to connect")
            first = charts(page)
            assert set(first) == {spec.series[0]["label"] for spec in PLOTS}
            page.get_by_text("Controller offline").wait_for(timeout=10_000)
            with controller_process(data, "--time-scale", "1"), ChannelClient(data) as client:
                during, after, shot_a, shot_b, settled, body = _run_trial(page, live, client)
        finally:
            browser.close()
    # Data keeps arriving in every chart: its newest time moves on, the forces canvas changes.
    for label, chart in after.items():
        assert chart["n"] > 50, label
        assert chart["last_x"] > during[label]["last_x"], label
    assert shot_a != shot_b, "the forces canvas did not change"
    # Each x axis spans its data (viser's would stay NaN had the open page got an empty push).
    for label, chart in settled.items():
        assert chart["scale_x"] == [chart["first_x"], chart["last_x"]], label
    # What the page holds is what the server sent: a running C3 trial in contact.
    assert during["p Idle"]["max"][4] == 2.0  # processed label reached Contact
    assert during["b"]["max"][0] == 400.0  # C3's b in contact
    assert 0.85 - 1e-6 <= during["b"]["min"][1] < 1.0  # alpha on its ramp from 1 to 0.85
    assert during["depth"]["max"][1] == pytest.approx(5.0)  # the target line
    assert "Trial 7" in body and "Condition C3" in body
    assert re.search(r"Phase (contact|target|retracted|done)", body), body
    assert SCREENSHOT.stat().st_size > 10_000


def _run_trial(page: Any, live: LiveView, client: ChannelClient) -> tuple[Any, ...]:
    """Arm a C3 trial: the page's charts in contact and 0.5 s later, two canvas shots, then
    (paused) the settled charts, the screenshot and the page's text."""
    sync_api = pytest.importorskip("playwright.sync_api")
    live.set_window(30)  # the trial stays in view even if the page lags
    client.request("arm", trial_id=7, condition=C3, target_depth_m=0.005)
    wait_for(lambda: "**Phase** contact" in live.panel_text, 20.0, "contact")
    during = wait_for(
        lambda: (c := charts(page))["depth"]["max"][0] > 2.0 and c, 20.0, "page depth"
    )
    fps = page.evaluate(_FPS_JS)
    print(f"live view in chromium: {fps:.1f} frames/s while a trial runs")
    assert fps > 0.5, fps  # docs/liveview.md says what to expect under software rendering
    time.sleep(0.5)
    after = charts(page)
    canvas = page.locator(".uplot canvas").first
    shot_a = canvas.screenshot()
    time.sleep(0.3)
    shot_b = canvas.screenshot()
    # Paused, the page settles on one set of plots: that is the screenshot.
    live.set_paused(True)
    wait_for(lambda: stable_x(page), 10.0, "the paused plots to settle in the page")
    with contextlib.suppress(sync_api.Error):  # the "software WebGL" notice, if shown
        page.locator(".mantine-Notification-closeButton").first.click(timeout=1000)
    settled = charts(page)
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOT))
    return during, after, shot_a, shot_b, settled, page.inner_text("body")
