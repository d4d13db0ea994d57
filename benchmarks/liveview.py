"""`phrilab bench liveview`: the control loop with and without two live-view clients.

    phrilab bench liveview --seconds 30 --json

One controller process runs at the given rate against the simulated plant, trial after trial
(condition C3; the subtask source is the simulation's truth, so trials run through every
phase and the view has motion to show; `--source model` adds an MLP of the paper's shape
with random weights, as in `phrilab bench loop`, whose trials mostly time out). It is
measured twice for the same duration: first with no live view at all, then with the live
view running in this process (as `phrilab serve` runs it) and two headless Chromium pages
(Debian's chromium through Playwright) connected to it. Compute time and lateness come from
every cycle's record, read by another process; missed deadlines from the controller's own
timer. The CPU used by this process (the live view's feed and viser) and by the browsers is
given alongside, with the load average, since the machine's other work moves these figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", type=float, default=500.0, help="loop rate, Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured time per case")
    parser.add_argument("--clients", type=int, default=2, help="browser pages in the 2nd case")
    parser.add_argument(
        "--source",
        choices=("oracle", "model"),
        default="oracle",
        help="subtask source: the simulation's truth (default) or a random-weight MLP",
    )
    parser.add_argument("--update-hz", type=float, default=25.0, help="live view push rate")
    parser.add_argument("--json", action="store_true")


def _cpu_s(pids: set[int]) -> float:
    """CPU time (user + system) of these processes so far, s."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def _descendants(root: int, name: str) -> set[int]:
    """Processes under `root` whose command name starts with `name`."""
    parent: dict[int, int] = {}
    comm: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        pid = int(entry)
        comm[pid] = stat[stat.index("(") + 1 : stat.rindex(")")]
        parent[pid] = int(stat.rsplit(")", 1)[1].split()[1])
    found = set()
    for pid in parent:
        p = pid
        while p > 1 and p != root:
            p = parent.get(p, 0)
        if p == root and comm[pid].startswith(name):
            found.add(pid)
    return found


def _pct(a: Any) -> dict[str, float]:
    import numpy as np

    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max())}


def _case(client: Any, tmp: Path, name: str, args: argparse.Namespace, arm: Any) -> dict[str, Any]:
    """One measured stretch: a reader process records every cycle; trials back to back."""
    import multiprocessing

    import numpy as np

    from benchmarks.loop import _reader
    from controller.stream import stream_name

    out = tmp / f"{name}.npz"
    reader = multiprocessing.get_context("spawn").Process(
        target=_reader, args=(stream_name(tmp), args.seconds, str(out))
    )
    start = client.request("status")["loop"]
    reader.start()
    trials = 0
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        status = client.request("status")
        if status["phase"] in ("none", "done", "aborted", "faulted"):
            if status["state"] != "running":
                client.request("reset")
            arm()
            trials += 1
        time.sleep(0.2)
    reader.join(timeout=args.seconds + 30)
    stop = client.request("status")["loop"]
    data = np.load(out)
    cycles = int(stop["total_cycles"] - start["total_cycles"])
    missed = int(stop["missed"] - start["missed"])
    return {
        "cycles": cycles,
        "compute_us": _pct(data["compute"]),
        "lateness_us": _pct(data["late"]),
        "missed_fraction": missed / cycles if cycles else float("nan"),
        "records_read": int(data["compute"].size),
        "lost": int(data["lost"]),
        "trials": trials,
        "loadavg_1min": os.getloadavg()[0],
    }


def measure(args: argparse.Namespace) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    from benchmarks import stop_process
    from benchmarks.loop import random_model, start_controller, wait_for
    from controller.conditions import library
    from controller.errors import InputError
    from phrilab.browser import chromium_path, launch
    from server.liveview import PLOTS, LiveView

    chromium_path()  # fail early, with the fix, if it is not installed
    if args.clients < 0:
        raise InputError("--clients must be >= 0")
    tmp = Path(tempfile.mkdtemp(prefix="phrilab-bench-liveview-"))
    model = random_model(tmp / "random.phm", args.rate) if args.source == "model" else None
    ctl, client = start_controller(tmp, args.rate)
    try:
        cond = library()["C3"].to_dict()
        source: dict[str, Any] = {"source": "oracle"}
        if model is not None:
            client.request("load_model", path=str(model))
            source = {"source": "model", "model": str(model)}
        trial = [0]

        def arm() -> None:
            trial[0] += 1
            client.request("arm", trial_id=trial[0], condition=cond, target_depth_m=0.005, **source)

        without = _case(client, tmp, "without", args, arm)
        me = os.getpid()
        with LiveView(tmp, port=0, update_hz=args.update_hz) as live, sync_playwright() as pw:
            browser = launch(pw)
            try:
                pages = [browser.new_context().new_page() for _ in range(args.clients)]
                for page in pages:
                    page.goto(live.url)
                for page in pages:
                    page.wait_for_function(
                        "n => Object.keys(window.__viserTestpoints?.uplots ?? {}).length === n",
                        arg=len(PLOTS),
                        timeout=60_000,
                    )
                wait_for(lambda: live.stats()["clients"] == args.clients, 30.0, "the pages")
                chrome = _descendants(me, "chrom")
                cpu0, own0, t0 = _cpu_s(chrome), os.times(), time.monotonic()
                pushes0, skipped0 = live.pushes, live.skipped_ticks
                with_clients = _case(client, tmp, "with", args, arm)
                dt = time.monotonic() - t0
                own1 = os.times()
                with_clients["liveview"] = {
                    "clients": live.stats()["clients"],
                    "pushes_per_s": (live.pushes - pushes0) / dt,
                    "skipped_ticks": live.skipped_ticks - skipped0,
                    "errors": live.errors,
                    "server_process_cpu_cores": (own1.user + own1.system - own0.user - own0.system)
                    / dt,
                    "browsers_cpu_cores": (_cpu_s(_descendants(me, "chrom")) - cpu0) / dt,
                }
            finally:
                browser.close()
        client.request("shutdown")
    finally:
        stop_process(ctl, None, timeout_s=15)
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "rate_hz": args.rate,
        "seconds": args.seconds,
        "source": args.source,
        "update_hz": args.update_hz,
        "cpus": os.cpu_count(),
        "without_clients": without,
        f"with_{_count(args.clients)}_clients": with_clients,
    }


def _count(n: int) -> str:
    return {0: "zero", 1: "one", 2: "two", 3: "three", 4: "four"}.get(n, str(n))


def run(args: argparse.Namespace) -> int:
    out = measure(args)
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"controller at {out['rate_hz']:g} Hz, {out['seconds']:g} s per case, "
        f"source {out['source']}, {out['cpus']} CPUs"
    )
    for key, case in out.items():
        if not isinstance(case, dict):
            continue
        c, lt = case["compute_us"], case["lateness_us"]
        print(
            f"  {key.replace('_', ' ')}: compute p50 {c['p50']:.0f} us, p99 {c['p99']:.0f} us, "
            f"max {c['max']:.0f} us; lateness p50 {lt['p50']:.0f} us, p99 {lt['p99']:.0f} us, "
            f"max {lt['max']:.0f} us; missed {case['missed_fraction'] * 100:.3f} % "
            f"({case['trials']} trials, load {case['loadavg_1min']:.1f})"
        )
        lv = case.get("liveview")
        if lv:
            print(
                f"    live view: {lv['pushes_per_s']:.1f} pushes/s, {lv['skipped_ticks']} ticks "
                f"skipped; server process {lv['server_process_cpu_cores']:.2f} cores, "
                f"browsers {lv['browsers_cpu_cores']:.2f} cores"
            )
    return 0
