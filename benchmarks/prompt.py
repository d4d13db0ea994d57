"""`phrilab bench prompt`: prompt latency, controller phase event -> page update, in a real
browser (Debian's Chromium through Playwright) during real simulated trials.

    phrilab bench prompt --json                       # the station's setup: real time, 1x
    phrilab bench prompt --trials 20 --time-scale 4 --no-realtime   # the test suite's setup

It starts `phrilab serve` (sim robot, fast participant) in a subprocess, opens /prompt, runs
--trials trials through the API and reads the page's hook (window.phrilabPrompt.applied).

Method: every prompt message carries `event_mono_ns`, the controller cycle that changed the
phase on CLOCK_MONOTONIC (the recorder maps the controller clock onto it, within ~0.3 ms).
The page stamps each update with performance.now() right after changing the DOM (`applied`)
and in the next animation frame (`painted`). performance.now() is mapped onto CLOCK_MONOTONIC
by clock sync: this process reads CLOCK_MONOTONIC before and after asking the page for
performance.now(), 40 times, and keeps the exchange with the shortest round trip (the offset's
error is at most half of it, reported). Latency = page time - event time. The server also
measures event -> the page's acknowledgement received (an upper bound, no clock sync).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PromptBenchConfig:
    trials: int = 10
    time_scale: float = 1.0
    rate_hz: int = 500
    realtime: bool = True  # controller and the server's prompt path ask for RT priority
    timeout_s: float = 600.0


def configure(parser: argparse.ArgumentParser) -> None:
    d = PromptBenchConfig()
    parser.add_argument("--trials", type=int, default=d.trials, help="simulated trials to run")
    parser.add_argument("--time-scale", type=float, default=d.time_scale, help="sim speed-up")
    parser.add_argument("--rate", type=int, default=d.rate_hz, help="loop rate, Hz (500, 1000)")
    parser.add_argument(
        "--no-realtime",
        dest="realtime",
        action="store_false",
        help="controller and server do not ask for real-time priority",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError

    if args.trials < 1 or not 0.1 <= args.time_scale <= 50:
        raise InputError("--trials must be >= 1 and --time-scale within 0.1-50")
    cfg = PromptBenchConfig(args.trials, args.time_scale, args.rate, args.realtime)
    result = measure(cfg)
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"prompt: {result['trials']} trials at time scale {cfg.time_scale:g}, "
        f"{result['phase_updates']} phase updates, {result['progress_updates']} depth updates; "
        f"clock sync +-{result['clock_sync_error_ms']:.3f} ms"
    )
    print(f"{'latency, ms':34}{'n':>6}{'p50':>9}{'p90':>9}{'p99':>9}{'max':>9}")
    for key, label in (
        ("phase_applied", "phase event -> page updated"),
        ("phase_painted", "phase event -> next frame"),
        ("phase_ack", "phase event -> ack at server"),
        ("detect", "phase event -> server saw it"),
        ("server_to_page", "server sent -> page updated"),
        ("progress_applied", "depth record -> page updated"),
    ):
        s = result["latency_ms"][key]
        if s["n"]:
            cells = "".join(
                f"{s[q]:9.2f}" if s[q] is not None else f"{'-':>9}"
                for q in ("p50", "p90", "p99", "max")
            )
            print(f"{label:34}{s['n']:6d}{cells}")
    return 0


def _stats(values: list[float]) -> dict[str, Any]:
    import numpy as np

    if not values:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {
        "n": int(a.size),
        **{f"p{q}": round(float(np.percentile(a, q)), 3) for q in (50, 90, 99)},
        "max": round(float(a.max()), 3),
    }


def measure(cfg: PromptBenchConfig) -> dict[str, Any]:
    """Run the benchmark; the figures `--json` prints."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import tempfile
    import time
    from pathlib import Path

    import httpx
    from playwright.sync_api import sync_playwright

    from benchmarks import stop_process
    from controller.errors import InputError
    from phrilab.browser import chromium_path, launch

    chromium_path()  # fail early, with the fix, if it is not installed
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = int(probe.getsockname()[1])
    token = "bench-" + os.urandom(8).hex()
    base = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="phrilab-bench-prompt-") as tmp:
        argv = [
            sys.executable,
            "-m",
            "phrilab",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(Path(tmp) / "data"),
            "--rate",
            str(cfg.rate_hz),
            "--sim-participant",
            "fast",
            "--time-scale",
            repr(cfg.time_scale),
        ] + ([] if cfg.realtime else ["--no-realtime"])
        env = {k: v for k, v in os.environ.items() if not k.startswith("PHRILAB_")}
        env["PHRILAB_OPERATOR_TOKEN"] = token
        log = open(Path(tmp) / "serve.log", "wb")
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        api = httpx.Client(
            base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=15.0
        )
        try:
            deadline = time.monotonic() + 90
            while True:
                try:
                    state = api.get("/api/controller").json()
                    if state.get("reachable") and state.get("status"):
                        break
                except (httpx.HTTPError, ValueError):
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    text = (Path(tmp) / "serve.log").read_text(errors="replace")
                    raise InputError(f"phrilab serve did not come up:\n{text[-2000:]}")
                time.sleep(0.2)
            with sync_playwright() as p:
                browser = launch(p)
                page = browser.new_page(viewport={"width": 1280, "height": 720})
                page.goto(base + "/prompt")
                page.wait_for_function("window.phrilabPrompt.connected", timeout=20_000)
                offset_ns, sync_error_ms = _clock_offset(page)
                done = _run_trials(api, cfg, time.monotonic() + cfg.timeout_s)
                time.sleep(0.3)  # the last frames
                applied = page.evaluate("window.phrilabPrompt.applied.slice()")
                browser.close()
            server_stats = api.get("/api/controller").json()["prompt"]
        finally:
            api.close()
            stop_process(proc, signal.SIGINT, timeout_s=30)
            log.close()

    def page_ns(ms: float | None) -> float | None:
        return None if ms is None else ms * 1e6 + offset_ns

    lat: dict[str, list[float]] = {
        k: []
        for k in ("phase_applied", "phase_painted", "detect", "server_to_page", "progress_applied")
    }
    n_phase = n_progress = 0
    for entry in applied:
        event = entry.get("event_mono_ns")
        if event is None:
            continue
        applied_ns = page_ns(entry["applied_ms"])
        assert applied_ns is not None
        if entry["cause"] == "phase":
            n_phase += 1
            lat["phase_applied"].append((applied_ns - event) / 1e6)
            painted = page_ns(entry.get("painted_ms"))
            if painted is not None:
                lat["phase_painted"].append((painted - event) / 1e6)
            if entry.get("detected_mono_ns"):
                lat["detect"].append((entry["detected_mono_ns"] - event) / 1e6)
            if entry.get("published_mono_ns"):
                lat["server_to_page"].append((applied_ns - entry["published_mono_ns"]) / 1e6)
        elif entry["cause"] == "progress":
            n_progress += 1
            lat["progress_applied"].append((applied_ns - event) / 1e6)
    ack = server_stats.get("ack_latency_ms") or {}
    stats = {k: _stats(v) for k, v in lat.items()}
    stats["phase_ack"] = {
        "n": ack.get("n", 0),
        "p50": ack.get("p50"),
        "p90": None,
        "p99": ack.get("p99"),
        "max": ack.get("max"),
    }
    return {
        "trials": done,
        "time_scale": cfg.time_scale,
        "rate_hz": cfg.rate_hz,
        "realtime": cfg.realtime,
        "phase_updates": n_phase,
        "progress_updates": n_progress,
        "clock_sync_error_ms": round(sync_error_ms, 3),
        "latency_ms": stats,
        "p99_ms": stats["phase_applied"]["p99"],
        "method": "page performance.now() mapped onto CLOCK_MONOTONIC by min-round-trip clock "
        "sync; controller event time from the recorder's clock map",
    }


def _clock_offset(page: Any, rounds: int = 40) -> tuple[float, float]:
    """(CLOCK_MONOTONIC ns - page performance.now() ns, its error bound in ms)."""
    import time

    best: tuple[float, float] | None = None
    for _ in range(rounds):
        before = time.monotonic_ns()
        now_ms = float(page.evaluate("window.phrilabPrompt.now()"))
        after = time.monotonic_ns()
        rtt = after - before
        if best is None or rtt < best[1]:
            best = ((before + after) / 2 - now_ms * 1e6, rtt)
    assert best is not None
    return best[0], best[1] / 2e6


def _run_trials(api: Any, cfg: PromptBenchConfig, deadline: float) -> int:
    import time

    from controller.errors import InputError

    api.post("/api/participants", json={"code": "BENCH", "consented_at": "2025-01-01T00:00:00Z"})
    reps = -(-cfg.trials // 3)
    prot = api.post(
        "/api/protocols",
        json={"name": "bench", "conditions": ["C1", "C2", "C3"], "repetitions": reps, "seed": 1},
    ).json()
    session = api.post(
        "/api/sessions", json={"participant_code": "BENCH", "protocol_id": prot["id"]}
    ).json()
    api.post(f"/api/sessions/{session['id']}/start").raise_for_status()
    trials = [t["id"] for t in session["trials"]][: cfg.trials]
    for trial_id in trials:
        armed = api.post(f"/api/trials/{trial_id}/arm")
        if armed.status_code != 200:
            raise InputError(f"arming trial {trial_id} failed: {armed.text}")
        while True:
            status = api.get(f"/api/trials/{trial_id}").json()["status"]
            if status in ("completed", "aborted", "faulted"):
                break
            if time.monotonic() > deadline:
                raise InputError("the benchmark ran out of time")
            time.sleep(0.1)
        time.sleep(0.2)
    return len(trials)
