"""The live view as an operator's browser reaches it: through `phrilab serve`'s /live/ proxy
(viser itself listens on loopback only), in Debian's Chromium. With the token the page loads,
its WebSocket connects through the proxy and the charts fill while a trial runs; without the
token the browser gets a 401 and nothing of viser's; a page of another origin holding the token
is refused on the WebSocket (closed before the handshake), so a site the operator visits
cannot read the stream.

Screenshot: artifacts/screenshots/live-proxy.png."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import pytest
from processes import start_session, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SHOT = Path(__file__).resolve().parent.parent / "artifacts" / "screenshots" / "live-proxy.png"
VIEWPORT = {"width": 1366, "height": 768}

# The newest time and point count of every chart the page holds (viser's test points).
_CHARTS_JS = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(({chart}) => ({
    label: chart.series[1].label, n: chart.data[0].length,
    last_x: chart.data[0].length ? chart.data[0][chart.data[0].length - 1] : null,
}))"""

# Open the proxy's WebSocket with the token in the query from this page and report how it
# ends: "open" if the server accepted it, else the close code the browser saw.
_OPEN_WS_JS = """url => new Promise(done => {
    const ws = new WebSocket(url, ["viser-v1.1.1"]);
    ws.onopen = () => { done("open"); ws.close(); };
    ws.onclose = e => done(String(e.code));
})"""


def test_the_live_view_through_the_proxy_in_a_browser(browser: Any, serve_process: Any) -> None:
    extra = ["--sim-participant", "fast", "--time-scale", "4", "--no-realtime"]
    with socket.socket() as probe:  # a free port for viser (tests run side by side)
        probe.bind(("127.0.0.1", 0))
        extra += ["--viser-port", str(probe.getsockname()[1])]
    station = serve_process(extra=extra)
    api = station.client()

    # Without the token: a 401 in words, no viser page.
    anonymous = browser.new_context(viewport=VIEWPORT).new_page()
    response = anonymous.goto(f"{station.base_url}/live/")
    assert response is not None and response.status == 401
    assert "operator token" in anonymous.inner_text("body")
    assert anonymous.evaluate("() => window.__viserTestpoints === undefined")

    # With the token: the page, its WebSocket through the proxy, the charts.
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{station.base_url}/live/?token={station.token}")
    page.wait_for_function(
        "() => Object.keys(window.__viserTestpoints?.uplots ?? {}).length >= 2", timeout=30_000
    )
    page.get_by_text("Controller", exact=False).first.wait_for(timeout=10_000)
    cookies = {c["name"]: c for c in context.cookies()}
    assert cookies["phrilab_live"]["httpOnly"] and cookies["phrilab_live"]["sameSite"] == "Strict"

    def filled() -> list[dict[str, Any]] | None:
        charts = page.evaluate(_CHARTS_JS)
        return charts if charts and all(c["n"] > 50 for c in charts) else None

    idle = {c["label"]: c["last_x"] for c in wait_for(filled, 30.0, "the charts to fill")}
    session = start_session(api, ["C3"])
    (trial,) = session["trials"]
    armed = api.post(f"/api/trials/{trial['id']}/arm")
    assert armed.status_code == 200, armed.text

    def since_arm() -> list[dict[str, Any]] | None:
        """The charts once their x is time since the arm (before it: the controller clock)."""
        charts = filled()
        return charts if charts and all(c["last_x"] < idle[c["label"]] for c in charts) else None

    during = wait_for(since_arm, 30.0, "the trial in the charts")
    wait_for(
        lambda: api.get(f"/api/trials/{trial['id']}").json()["status"] == "completed",
        60.0,
        "the trial to complete",
    )
    after = {c["label"]: c["last_x"] for c in page.evaluate(_CHARTS_JS)}
    assert all(after[c["label"]] > c["last_x"] for c in during), (during, after)
    assert "Trial " in page.inner_text("body")
    SHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOT))
    assert not errors, errors

    # Another origin, even holding the token, is refused on the WebSocket: the server closes
    # before the handshake (an HTTP 403), which a browser reports as 1006; the same request
    # from the live view's own page opens.
    ws_url = f"ws://127.0.0.1:{station.port}/live?token={station.token}"
    assert page.evaluate(_OPEN_WS_JS, ws_url) == "open"
    other = browser.new_context(viewport=VIEWPORT).new_page()
    other.goto("data:text/html,<title>elsewhere</title>")
    assert other.evaluate(_OPEN_WS_JS, ws_url) == "1006"
