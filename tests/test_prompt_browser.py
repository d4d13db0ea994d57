"""The participant's prompt: the screens it computes (a table), and the page in a real
Chromium (Debian's, driven by Playwright) during a real simulated trial: START -> progress ->
RETRACT -> rest, legible (size, WCAG contrast), and reconnecting by itself.
Screenshots go to artifacts/screenshots/."""

from __future__ import annotations

import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.wire import SafetyFlag, TrialPhase
from server.prompts import ControllerState, PromptInputs, prompt_for

SCREENSHOTS = Path(__file__).resolve().parent.parent / "artifacts" / "screenshots"
UP = ControllerState.UP

# (inputs, screen, title, progress)
TABLE: list[tuple[PromptInputs, str, str, float | None]] = [
    (PromptInputs(controller=ControllerState.STARTING), "waiting", "Please wait", None),
    (PromptInputs(controller=UP), "waiting", "Please wait", None),
    (PromptInputs(controller=UP, phase=TrialPhase.HOMING), "homing", "Get ready", None),
    (PromptInputs(controller=UP, phase=TrialPhase.ARMED), "start", "START", None),
    (PromptInputs(controller=UP, phase=TrialPhase.DRIVING), "driving", "", None),
    (
        PromptInputs(controller=UP, phase=TrialPhase.CONTACT, depth_m=0.002, target_depth_m=0.005),
        "progress",
        "Drill",
        0.4,
    ),
    (
        PromptInputs(controller=UP, phase=TrialPhase.CONTACT, depth_m=0.009, target_depth_m=0.005),
        "progress",
        "Drill",
        1.0,
    ),
    (
        PromptInputs(controller=UP, phase=TrialPhase.CONTACT, depth_m=-0.001),
        "progress",
        "Drill",
        0.0,
    ),
    (PromptInputs(controller=UP, phase=TrialPhase.TARGET), "retract", "RETRACT", None),
    (PromptInputs(controller=UP, phase=TrialPhase.RETRACTED), "rest", "Well done", None),
    (PromptInputs(controller=UP, phase=TrialPhase.DONE), "rest", "Well done", None),
    (PromptInputs(controller=UP, phase=TrialPhase.ABORTED), "stopped", "Trial stopped", None),
    (PromptInputs(controller=UP, phase=TrialPhase.FAULTED), "stopped", "Trial stopped", None),
    (
        PromptInputs(controller=UP, phase=TrialPhase.DONE, session_status="paused"),
        "paused",
        "Paused",
        None,
    ),
    (
        PromptInputs(controller=UP, phase=TrialPhase.ARMED, session_status="paused"),
        "start",
        "START",
        None,
    ),  # a running trial outranks the pause
    (PromptInputs(controller=UP, session_status="completed"), "complete", "Thank you", None),
    (
        PromptInputs(controller=UP, phase=TrialPhase.CONTACT, latched=int(SafetyFlag.ESTOP)),
        "fault",
        "STOP",
        None,
    ),
    (PromptInputs(controller=UP, latched=int(SafetyFlag.FORCE_LIMIT)), "fault", "STOP", None),
    (
        PromptInputs(controller=ControllerState.DOWN, phase=TrialPhase.ARMED),
        "fault",
        "Please wait",
        None,
    ),
]


@pytest.mark.parametrize(("inputs", "screen", "title", "progress"), TABLE)
def test_prompt_for(inputs: PromptInputs, screen: str, title: str, progress: float | None) -> None:
    prompt = prompt_for(inputs)
    assert (prompt["screen"], prompt["title"]) == (screen, title)
    if progress is None:
        assert prompt["progress"] is None
    else:
        assert prompt["progress"] == pytest.approx(progress)


def test_rest_screen_counts_trials_and_nothing_personal() -> None:
    prompt = prompt_for(
        PromptInputs(controller=UP, phase=TrialPhase.DONE, trial_number=3, n_trials=12)
    )
    assert prompt["detail"] == "Trial 3 of 12 done. Rest until the next one."
    assert set(prompt) == {
        "screen",
        "title",
        "detail",
        "progress",
        "depth_mm",
        "target_mm",
        "phase",
        "label",
        "trial",
    }


# ---------------------------------------------------------------------------- the browser


def _luminance(rgb: tuple[int, int, int]) -> float:
    """WCAG 2 relative luminance of an sRGB colour."""

    def channel(c: int) -> float:
        s = c / 255.0
        return s / 12.92 if s <= 0.04045 else ((s + 0.055) / 1.055) ** 2.4

    r, g, b = (channel(c) for c in rgb)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def contrast(fg: str, bg: str) -> float:
    def parse(css: str) -> tuple[int, int, int]:
        values = [int(float(v)) for v in re.findall(r"[\d.]+", css)[:3]]
        return values[0], values[1], values[2]

    a, b = sorted((_luminance(parse(fg)), _luminance(parse(bg))), reverse=True)
    return (a + 0.05) / (b + 0.05)


def test_contrast_oracle() -> None:
    assert contrast("rgb(0, 0, 0)", "rgb(255, 255, 255)") == pytest.approx(21.0)
    assert contrast("rgb(119, 119, 119)", "rgb(255, 255, 255)") == pytest.approx(4.48, abs=0.01)


def applied(page: Any) -> list[dict[str, Any]]:
    return page.evaluate("window.phrilabPrompt.applied.slice()")  # type: ignore[no-any-return]


def wait_for(condition: Callable[[], Any], timeout_s: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_page_goes_through_start_progress_retract_in_a_real_trial(
    browser: Any, serve_process: Callable[..., Any]
) -> None:
    server = serve_process()
    client = server.client()
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    page.goto(server.base_url + "/prompt")
    wait_for(lambda: page.evaluate("window.phrilabPrompt.connected"))
    assert page.evaluate("document.body.dataset.screen") == "waiting"

    consented = "2025-01-01T00:00:00Z"
    client.post("/api/participants", json={"code": "P-HIDDEN", "consented_at": consented})
    prot = client.post("/api/protocols", json={"name": "b", "conditions": ["C3"], "repetitions": 2})
    session = client.post(
        "/api/sessions", json={"participant_code": "P-HIDDEN", "protocol_id": prot.json()["id"]}
    ).json()
    client.post(f"/api/sessions/{session['id']}/start").raise_for_status()
    trial_id = session["next_trial_id"]
    client.post(f"/api/trials/{trial_id}/arm").raise_for_status()
    wait_for(lambda: client.get(f"/api/trials/{trial_id}").json()["status"] == "completed")
    wait_for(lambda: page.evaluate("document.body.dataset.screen") == "rest")

    log = applied(page)
    screens = [e["screen"] for e in log]
    order = [s for i, s in enumerate(screens) if i == 0 or s != screens[i - 1]]
    wanted = ["start", "driving", "progress", "retract", "rest"]
    positions = [order.index(s) for s in wanted]
    assert positions == sorted(positions), order
    progress = [e["progress"] for e in log if e["screen"] == "progress"]
    assert len(progress) >= 3 and progress[0] < 0.5 and progress[-1] > 0.5
    assert progress == sorted(progress)  # the deepest point so far: the bar never shrinks
    assert "connecting" not in screens
    phase_driven = [e for e in log if e["cause"] == "phase"]
    assert phase_driven and all(e["event_mono_ns"] for e in phase_driven)
    assert "P-HIDDEN" not in page.content()
    state = client.get("/api/controller").json()["prompt"]
    assert state["clients"] == 1 and state["ack_latency_ms"]["n"] >= len(phase_driven)

    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    last = {e["screen"]: e for e in log}
    samples = {
        "start": {"screen": "start", "title": "START", "detail": ""},
        "progress": {
            "screen": "progress",
            "title": "Drill",
            "detail": "3.1 of 5.0 mm",
            "progress": 0.62,
        },
        "retract": {"screen": "retract", "title": "RETRACT", "detail": "Pull the drill back out"},
        "rest": {
            "screen": "rest",
            "title": "Well done",
            "detail": "Trial 1 of 2 done. Rest until the next one.",
            "trial": {"number": 1, "of": 2},
        },
        "paused": {"screen": "paused", "title": "Paused", "detail": "Take a break"},
        "fault": {
            "screen": "fault",
            "title": "STOP",
            "detail": "Let go of the handle. The operator will help you.",
        },
        "waiting": {
            "screen": "waiting",
            "title": "Please wait",
            "detail": "The next trial starts soon",
        },
    }
    assert set(last) >= {"start", "progress", "retract", "rest"}
    for name, message in samples.items():
        page.evaluate("m => window.phrilabPrompt.render(m)", message)
        style = page.evaluate(
            """() => { const t = document.getElementById('title');
                       const s = getComputedStyle(t), b = getComputedStyle(document.body);
                       return {size: parseFloat(s.fontSize), fg: s.color, bg: b.backgroundColor,
                               h: window.innerHeight}; }"""
        )
        # Two metres away, 1.5 cm letters are easy to read; on a 24" 1080p screen 1 vh ~ 3 mm.
        assert style["size"] >= 0.12 * style["h"], (name, style)
        assert contrast(style["fg"], style["bg"]) >= 7.0, (name, style)  # WCAG AAA
        page.screenshot(path=str(SCREENSHOTS / f"prompt-{name}.png"))
    bar = page.evaluate(
        "m => { window.phrilabPrompt.render(m); "
        "return document.getElementById('fill').style.width; }",
        samples["progress"],
    )
    assert bar == "62%"


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_page_reconnects_by_itself(browser: Any, serve_process: Callable[..., Any]) -> None:
    server = serve_process(extra=["--no-controller"])
    page = browser.new_page(viewport={"width": 800, "height": 600})
    page.goto(server.base_url + "/prompt")
    wait_for(lambda: page.evaluate("window.phrilabPrompt.connected"))
    assert page.evaluate("window.phrilabPrompt.connects") == 1
    assert server.signal(signal.SIGINT) == 0
    wait_for(lambda: not page.evaluate("window.phrilabPrompt.connected"), 10)
    assert page.is_visible("#offline")
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "prompt-connecting.png"))
    server.start(wait_controller=False)
    wait_for(lambda: page.evaluate("window.phrilabPrompt.connected"), 20)
    assert page.evaluate("window.phrilabPrompt.connects") == 2
    assert not page.is_visible("#offline")
    assert page.evaluate("document.body.dataset.screen") == "waiting"
