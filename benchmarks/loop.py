"""`phrilab bench loop`: the real-time loop, measured as it runs.

    phrilab bench loop --rate 1000 --seconds 60 --json
    phrilab bench loop --rate 500 --seconds 60 --robot udp --json
    phrilab bench loop --robot franka-sim --seconds 60 --json

A controller process runs the full chain every cycle — window, MLP-sized inference (the
given model, or random weights of the paper's shape), subtask processor, adaptation, FOAC
with its full memory (condition C3), safety — against the simulated plant (in-process, or
the UDP robot peer as a separate process, or the franka-sim test robot through libfranka with
two emulated Net F/T boxes whose force swings +-10 N at 0.5 Hz), trial after trial, while
another process reads the shared-memory stream. Compute time and lateness come from every
cycle's record (read by
that process); missed deadlines from the controller's own timer.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import stop_process


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    parser.add_argument("--seconds", type=float, default=60.0, help="measured duration")
    parser.add_argument("--robot", choices=("sim", "udp", "franka-sim"), default="sim")
    parser.add_argument("--model", help="classifier model file (default: random weights)")
    parser.add_argument("--condition", default="C3")
    parser.add_argument(
        "--no-warm", action="store_true", help="controller without cache warming (to compare)"
    )
    parser.add_argument(
        "--records",
        type=Path,
        help="also save every cycle's compute_us, lateness_us, t_s and seq here (.npz)",
    )
    parser.add_argument("--json", action="store_true")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def random_model(path: Path, rate_hz: float, seed: int = 0) -> Path:
    """A model file with random weights of the paper's shape (180-75x5-3)."""
    import numpy as np

    from controller.mlp import encode_model, write_model

    rng = np.random.default_rng(seed)
    sizes = [180, 75, 75, 75, 75, 75, 3]
    kernels = [
        rng.normal(0, 1 / np.sqrt(a), (a, b)).astype("f4")
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    biases = [np.zeros(b, "f4") for b in sizes[1:]]
    data = encode_model(
        kernels,
        biases,
        mean=np.zeros(3),
        std=np.ones(3),
        window=60,
        rate_hz=rate_hz,
        info={"name": "random weights (benchmark)"},
    )
    return write_model(path, data)


# record field -> name in the reader's file (and in --records)
_KEPT = {"compute_us": "compute", "lateness_us": "late", "t_s": "t_s", "seq": "seq"}


def _reader(name: str, seconds: float, out: str) -> None:
    """Another process: read every record of the stream for `seconds`; save timings."""
    import numpy as np

    from controller.stream import StreamReader

    reader = StreamReader(name, start="newest")
    kept: dict[str, list[Any]] = {field: [] for field in _KEPT.values()}
    lost = torn = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        chunk = reader.read()
        lost += chunk.lost
        torn += chunk.torn
        if chunk.records.size:
            for key, field in _KEPT.items():
                kept[field].append(chunk.records[key].copy())
        time.sleep(0.002)
    arrays: dict[str, Any] = {f: np.concatenate(v) if v else np.zeros(0) for f, v in kept.items()}
    np.savez(out, lost=lost, torn=torn, **arrays)


def wait_for(predicate: Any, timeout_s: float, what: str) -> Any:
    """The predicate's first truthy value, polled every 50 ms; RuntimeError after timeout_s."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise RuntimeError(f"timed out waiting for {what}")


def _steal_ms() -> float | None:
    """Time the hypervisor ran something else on this machine's CPUs (/proc/stat), ms."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return float(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def start_controller(
    data_dir: Path, rate_hz: float, *extra: str
) -> tuple[subprocess.Popen[bytes], Any]:
    """`phrilab controller` on data_dir (fast simulated participant) and a ChannelClient to
    it, once it answers its channel (RuntimeError after 30 s, the process killed)."""
    from controller.channel import ChannelClient

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "phrilab",
            "controller",
            "--data-dir",
            str(data_dir),
            "--rate",
            f"{rate_hz:g}",
            "--sim-participant",
            "fast",
            *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    client = ChannelClient(data_dir)
    try:
        wait_for(client.answers, 30.0, "the controller")
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, client


def _start_franka(tmp: Path, started: list[Any]) -> tuple[str, list[str]]:
    """franka-sim on a loopback address (FCI limits and communication constraints enforced)
    and two Net F/T emulators; the controller's --robot and --sensors. Appends what it
    started to `started` (each has stop())."""
    import math

    from benchmarks.franka_sim import FrankaSim
    from controller.drivers.netft_emulator import NetFTEmulator

    t0 = time.monotonic()

    def push() -> tuple[float, ...]:  # a participant pushing and pulling: x stays near home
        return (0.0, 0.0, 10.0 * math.sin(math.pi * (time.monotonic() - t0)), 0.0, 0.0, 0.0)

    started.append(FrankaSim.start(log_dir=tmp))
    boxes = [NetFTEmulator(push, name=n).start() for n in ("interaction", "human")]
    started.extend(boxes)
    ports = ",".join(f"127.0.0.1:{b.port}" for b in boxes)
    return started[0].url, ["--sensors", f"netft://{ports}"]


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from controller.channel import ChannelError, CommandRefused
    from controller.conditions import library
    from controller.stream import stream_name

    tmp = Path(tempfile.mkdtemp(prefix="phrilab-bench-loop-"))
    model = Path(args.model) if args.model else random_model(tmp / "random.phm", args.rate)
    procs: list[subprocess.Popen[bytes]] = []  # the peer, if any, then the controller
    robot = "sim"
    sensors: list[str] = []
    franka: list[Any] = []  # the franka-sim server and the two Net F/T boxes, if any
    try:
        if args.robot == "udp":
            port = _free_port()
            peer = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "phrilab",
                    "sim-robot",
                    "--listen",
                    f"127.0.0.1:{port}",
                    "--rate",
                    f"{args.rate:g}",
                    "--participant",
                    "fast",
                    "--realtime",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            procs.append(peer)
            robot = f"udp://127.0.0.1:{port}"
            time.sleep(1.0)
        if args.robot == "franka-sim":
            robot, sensors = _start_franka(tmp, franka)
        extra = ["--robot", robot, *sensors] + (["--no-warm"] if args.no_warm else [])
        ctl, client = start_controller(tmp, args.rate, *extra)
        procs.append(ctl)
        client.request("load_model", path=str(model))
        cond = library()[args.condition].to_dict()
        ctx = multiprocessing.get_context("spawn")
        out = str(tmp / "timings.npz")
        reader = ctx.Process(target=_reader, args=(stream_name(tmp), args.seconds, out))
        first = client.request("status")
        start, granted = first["loop"], first["os"]
        steal0 = _steal_ms()
        load0 = os.getloadavg()[0]
        reader.start()
        end = time.monotonic() + args.seconds
        trial = trials = refused = faulted = 0
        last_refusal = ""
        phase = "none"
        while time.monotonic() < end:
            status = client.request("status")
            if status["phase"] != phase and status["phase"] == "faulted":
                faulted += 1
            phase = status["phase"]
            if phase in ("none", "done", "aborted", "faulted"):
                if status["state"] != "running":
                    client.request("reset")
                trial += 1
                try:
                    client.request(
                        "arm",
                        trial_id=trial,
                        condition=cond,
                        target_depth_m=0.005,
                        source="model",
                        model=str(model),
                    )
                    trials += 1
                except CommandRefused as exc:
                    # a safety stop or a robot fault since the status: reset, arm again
                    refused += 1
                    last_refusal = str(exc)
                    with contextlib.suppress(ChannelError):
                        client.request("reset")
            time.sleep(0.2)
        reader.join(timeout=args.seconds + 30)
        final = client.request("status")
        stop, link = final["loop"], final["robot"]["link"]
        steal1 = _steal_ms()
        client.request("shutdown")
        data = np.load(out)
        if args.records is not None:
            kept: dict[str, Any] = {f: data[f] for f in _KEPT.values()}
            np.savez(args.records, **kept)
    finally:
        for i, p in enumerate(reversed(procs)):  # the controller (shut down above), the peer
            # the peer runs until told; SIGTERM lets it restore the OS state
            stop_process(p, signal.SIGTERM if i > 0 else None)
        for thing in reversed(franka):
            thing.stop()
    compute, late = data["compute"], data["late"]

    def pct(a: Any) -> dict[str, float]:
        if a.size == 0:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
        p50, p99 = np.percentile(a, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(a.max())}

    cycles = int(stop["total_cycles"] - start["total_cycles"])
    missed = int(stop["missed"] - start["missed"])
    return {
        "rate_hz": args.rate,
        "cycles": cycles,
        "compute_us": pct(compute),
        "lateness_us": pct(late),
        "missed_fraction": missed / cycles if cycles else float("nan"),
        "records_read": int(compute.size),
        "lost": int(data["lost"]),
        "torn": int(data["torn"]),
        "trials": trials,
        "trials_faulted": faulted,
        "arms_refused": refused,
        "last_refusal": last_refusal,
        "robot": args.robot,
        "model": str(model) if args.model else "random weights",
        "warm": not args.no_warm,
        "os": granted,
        # the VM's vCPUs taken away by the host during the run (both CPUs): stalls of 1-6 ms
        "host_steal_ms": None if steal0 is None or steal1 is None else steal1 - steal0,
        # other work on the machine: 1-minute load average at the start and the end
        "load_avg": [load0, os.getloadavg()[0]],
        "robot_link": link,
    }


def run(args: argparse.Namespace) -> int:
    if args.records is not None and not args.records.parent.is_dir():
        print(f"phrilab bench loop: --records: no directory {args.records.parent}", file=sys.stderr)
        return 2
    if args.robot == "franka-sim" and args.rate != 1000:
        print("phrilab bench loop: --robot franka-sim runs at --rate 1000 only", file=sys.stderr)
        return 2
    out = measure(args)
    if args.json:
        print(json.dumps(out))
        return 0
    c, lt = out["compute_us"], out["lateness_us"]
    print(
        f"{out['cycles']} cycles at {out['rate_hz']:g} Hz ({out['robot']} robot, "
        f"{out['trials']} trials): compute p50 {c['p50']:.0f} us, p99 {c['p99']:.0f} us, "
        f"max {c['max']:.0f} us; lateness p50 {lt['p50']:.0f} us, p99 {lt['p99']:.0f} us, "
        f"max {lt['max']:.0f} us; missed {out['missed_fraction'] * 100:.3f} %"
        + (f"; host steal {out['host_steal_ms']:.0f} ms" if out["host_steal_ms"] else "")
    )
    print("OS: " + ", ".join(f"{k} {v}" for k, v in out["os"].items()))
    return 0
