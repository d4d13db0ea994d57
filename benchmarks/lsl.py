"""`phrilab bench lsl`: the control loop with and without the LSL outlets and their inlets.

    phrilab bench lsl --rate 1000 --seconds 15 --rounds 2 --json

One controller process (real-time priority where the OS grants it) runs trials back to back
against the simulated plant (condition C3, the simulation's truth as subtask source, so every
phase and marker occurs). It is measured in alternating stretches of the same length: without
LSL, then with the outlets (server.lsl.LslOutlet, in this process as `phrilab serve --lsl`
runs them) and a pylsl inlet on each stream pulling in a thread (a LabRecorder's share of the
work), `--rounds` times. Compute time and lateness come from every cycle's record, read by
another process; missed deadlines from the controller's own timer. The with/without ratios
of those figures are the outlet's cost to the loop; this process's CPU use (outlet thread
plus inlets) is given alongside, with the load average. liblsl is kept on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    parser.add_argument("--seconds", type=float, default=15.0, help="measured time per stretch")
    parser.add_argument("--rounds", type=int, default=2, help="without/with pairs")
    parser.add_argument("--json", action="store_true")


class _Inlets:
    """A pylsl inlet on each stream of `station`, pulled in a thread until stop()."""

    def __init__(self, pylsl: Any, station: str) -> None:
        self.inlets = []
        for stream in ("data", "events"):
            found = pylsl.resolve_byprop("source_id", f"phrilab/{station}/{stream}", timeout=10)
            if not found:
                raise RuntimeError(f"LSL stream {stream} of {station} not found")
            inlet = pylsl.StreamInlet(found[0], max_buflen=30)
            inlet.open_stream(10)
            self.inlets.append(inlet)
        self.samples = self.markers = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-inlets", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        data, events = self.inlets
        while not self._stop.is_set():
            self.samples += len(data.pull_chunk(timeout=0.02, max_samples=4096)[1])
            self.markers += len(events.pull_chunk(timeout=0.0)[1])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for inlet in self.inlets:
            inlet.close_stream()


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def measure(args: argparse.Namespace) -> dict[str, Any]:
    from benchmarks import stop_process
    from benchmarks.liveview import _case
    from benchmarks.loop import start_controller
    from controller.conditions import library
    from controller.errors import InputError
    from server.lsl import LslOutlet
    from server.lsl.config import use_machine_only

    if args.rounds < 1 or args.seconds <= 0:
        raise InputError("--rounds must be >= 1 and --seconds > 0")
    tmp = Path(tempfile.mkdtemp(prefix="phrilab-bench-lsl-"))
    use_machine_only(tmp)  # before this process's first liblsl call
    import pylsl

    station = f"bench-{os.getpid()}"
    ctl, client = start_controller(tmp, args.rate)
    cases: list[dict[str, Any]] = []
    try:
        cond = library()["C3"].to_dict()
        trial = [0]

        def arm() -> None:
            trial[0] += 1
            client.request(
                "arm", trial_id=trial[0], condition=cond, target_depth_m=0.005, source="oracle"
            )

        for r in range(args.rounds):
            cases.append({"lsl": False, **_case(client, tmp, f"without-{r}", args, arm)})
            outlet = LslOutlet(tmp, station=station, rate_hz=args.rate)
            outlet.start()
            inlets = _Inlets(pylsl, station)
            try:
                own0, t0 = os.times(), time.monotonic()
                pushed0, markers0 = outlet.samples_pushed, outlet.markers_pushed
                received0 = inlets.samples
                case = _case(client, tmp, f"with-{r}", args, arm)
                dt = time.monotonic() - t0
                own1 = os.times()
            finally:
                inlets.stop()
                outlet.stop()
            stats = outlet.stats()
            case["outlet"] = {
                "samples_per_s": (stats["samples_pushed"] - pushed0) / dt,
                "markers": stats["markers_pushed"] - markers0,
                "received_per_s": (inlets.samples - received0) / dt,
                "markers_received": inlets.markers,
                "lost": stats["lost"],
                "seq_jumps": stats["seq_jumps"],
                "bench_process_cpu_cores": (own1.user + own1.system - own0.user - own0.system) / dt,
            }
            cases.append({"lsl": True, **case})
        client.request("shutdown")
    finally:
        stop_process(ctl, None, timeout_s=15)
        shutil.rmtree(tmp, ignore_errors=True)

    def mean(key: str, sub: str | None, lsl: bool) -> float:
        vals = [c[key][sub] if sub else c[key] for c in cases if c["lsl"] is lsl]
        return sum(vals) / len(vals)

    ratios = {
        f"{key}_{sub}" if sub else key: _ratio(mean(key, sub, True), mean(key, sub, False))
        for key, sub in (
            ("compute_us", "p50"),
            ("compute_us", "p99"),
            ("lateness_us", "p50"),
            ("lateness_us", "p99"),
            ("missed_fraction", None),
        )
    }
    return {
        "rate_hz": args.rate,
        "seconds": args.seconds,
        "rounds": args.rounds,
        "cpus": os.cpu_count(),
        "cases": cases,
        "with_over_without": ratios,
    }


def run(args: argparse.Namespace) -> int:
    out = measure(args)
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"controller at {out['rate_hz']:g} Hz, {out['seconds']:g} s per stretch, "
        f"{out['rounds']} rounds, {out['cpus']} CPUs"
    )
    for case in out["cases"]:
        c, lt = case["compute_us"], case["lateness_us"]
        print(
            f"  {'with LSL   ' if case['lsl'] else 'without LSL'}: compute p50 {c['p50']:.0f} us, "
            f"p99 {c['p99']:.0f} us; lateness p50 {lt['p50']:.0f} us, p99 {lt['p99']:.0f} us, "
            f"max {lt['max']:.0f} us; missed {case['missed_fraction'] * 100:.3f} % "
            f"({case['trials']} trials, load {case['loadavg_1min']:.1f})"
        )
        o = case.get("outlet")
        if o:
            print(
                f"    outlet: {o['samples_per_s']:.0f} samples/s pushed, "
                f"{o['received_per_s']:.0f}/s received, {o['markers']} markers, "
                f"{o['seq_jumps']} seq jumps; this process {o['bench_process_cpu_cores']:.2f} cores"
            )
    print("with/without: " + ", ".join(f"{k} {v:.2f}" for k, v in out["with_over_without"].items()))
    return 0
