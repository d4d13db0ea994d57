"""`phrilab bench stream`: latency of the shared-memory stream, writer -> reader in another process.

A writer process paced at --rate-hz stamps each record's `t_s` with CLOCK_MONOTONIC just before
writing it; this process reads, polling every --poll-ms, and takes latency = the time it saw a
record minus that stamp (CLOCK_MONOTONIC is system-wide). The writer also times its writes
(even cycles) and, as the floor to read them against, a call to an empty function right after
the same sleep (odd cycles, before that cycle's write).

    phrilab bench stream --seconds 10 --json
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class StreamBenchConfig:
    seconds: float = 10.0
    rate_hz: float = 1000.0
    poll_ms: float = 0.5
    capacity: int = 65536
    work_us: float = 0.0  # busy numpy work before each write, us (the loop's own cycle)
    tight_writes: int = 100_000  # back-to-back writes timed for the writer's best-case cost


def configure(parser: argparse.ArgumentParser) -> None:
    d = StreamBenchConfig()
    parser.add_argument("--seconds", type=float, default=d.seconds, help="writer run time, s")
    parser.add_argument("--rate-hz", type=float, default=d.rate_hz, help="writer rate, Hz")
    parser.add_argument("--poll-ms", type=float, default=d.poll_ms, help="reader sleep, ms")
    parser.add_argument("--capacity", type=int, default=d.capacity, help="ring capacity, records")
    parser.add_argument(
        "--work-us",
        type=float,
        default=d.work_us,
        help="busy numpy work before each write, us, as a controller cycle would do (0: none)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError

    if args.seconds <= 0 or args.rate_hz <= 0 or args.capacity < 1:
        raise InputError("--seconds, --rate-hz and --capacity must be positive")
    if args.poll_ms < 0 or not 0 <= args.work_us < 1e6 / args.rate_hz:
        raise InputError("--poll-ms must be >= 0 and --work-us within one period")
    cfg = StreamBenchConfig(
        args.seconds, args.rate_hz, args.poll_ms, args.capacity, work_us=args.work_us
    )
    result = measure(cfg)
    if args.json:
        print(json.dumps(result))
        return 0
    lat, cost = result["latency_ms"], result["write_us"]
    print(
        f"stream: {result['records']} of {result['written']} records at {cfg.rate_hz:g} Hz "
        f"for {cfg.seconds:g} s, reader polling every {cfg.poll_ms:g} ms, "
        f"{cfg.work_us:g} us of work before each write"
    )
    print(f"{'':22}{'p50':>9}{'p99':>9}{'max':>9}")
    print(f"{'latency, ms':22}{lat['p50']:9.3f}{lat['p99']:9.3f}{lat['max']:9.3f}")
    print(f"{'write (paced), us':22}{cost['p50']:9.2f}{cost['p99']:9.2f}{cost['max']:9.2f}")
    floor = result["empty_call_us"]
    print(f"{'empty call, us':22}{floor['p50']:9.2f}{floor['p99']:9.2f}{floor['max']:9.2f}")
    print(f"write (back to back): {result['write_us_tight']:.2f} us mean")
    print(f"lost {result['lost']}, torn {result['torn']}, out of order {result['out_of_order']}")
    return 0


def measure(cfg: StreamBenchConfig) -> dict[str, Any]:
    """Run the writer in a spawned process and read it here; figures as `--json` prints them."""
    import multiprocessing as mp
    import time

    import numpy as np

    from controller.stream import StreamError, StreamReader, WriterState

    name = f"phrilab-bench-stream-{os.getpid()}"
    tight_us = _tight_write_cost_us(name + "-tight", cfg.tight_writes)
    ctx = mp.get_context("spawn")
    writer = ctx.Process(target=_writer_main, args=(name, cfg), daemon=True)
    writer.start()
    try:
        reader = StreamReader(name, start="oldest", wait_s=30.0)
        lat_s: list[np.ndarray] = []
        seqs: list[np.ndarray] = []
        poll_s = cfg.poll_ms * 1e-3
        while True:
            finished = reader.state != WriterState.OPEN  # read once more after the last write
            chunk = reader.read()
            now_s = time.monotonic_ns() * 1e-9
            if len(chunk):
                lat_s.append(now_s - chunk.records["t_s"])
                seqs.append(chunk.records["seq"])
            if finished:
                break
            if not writer.is_alive() and reader.state == WriterState.OPEN:
                raise StreamError(f"the bench writer died (exit code {writer.exitcode})")
            time.sleep(poll_s)
        status = reader.status() or {}
        lost, torn = reader.records.lost, reader.records.torn
        reader.close()
        writer.join(10.0)
    finally:
        if writer.is_alive():
            writer.kill()
            writer.join()
    lat_ms = np.concatenate(lat_s) * 1e3 if lat_s else np.zeros(1)
    seq = np.concatenate(seqs) if seqs else np.zeros(0, np.uint64)
    return {
        "records": int(len(seq)),
        "latency_ms": _percentiles(lat_ms, 4),
        "written": int(status.get("written", 0)),
        "lost": lost,
        "torn": torn,
        "out_of_order": int(np.count_nonzero(np.diff(seq.astype(np.int64)) != 1)),
        "write_us": status.get("write_us", {}),
        "empty_call_us": status.get("empty_call_us", {}),
        "write_us_tight": round(tight_us, 3),
        "writer_late_ms": status.get("late_ms", {}),
        "seconds": cfg.seconds,
        "rate_hz": cfg.rate_hz,
        "poll_ms": cfg.poll_ms,
        "work_us": cfg.work_us,
    }


def _percentiles(x: Any, digits: int) -> dict[str, float]:
    import numpy as np

    p50, p99 = np.percentile(x, [50, 99])
    return {
        "p50": round(float(p50), digits),
        "p99": round(float(p99), digits),
        "max": round(float(np.max(x)), digits),
    }


def _tight_write_cost_us(name: str, n: int) -> float:
    """Mean cost of one write, back to back (warm caches): the writer's best case."""
    import time

    from controller.stream import StreamWriter
    from controller.wire import empty_records

    rec = empty_records(1)
    with StreamWriter(name, capacity=65536) as w:
        for _ in range(1000):
            w.write(rec)
        t0 = time.perf_counter_ns()
        for _ in range(n):
            w.write(rec)
        return (time.perf_counter_ns() - t0) / n / 1e3


def _writer_main(name: str, cfg: StreamBenchConfig) -> None:
    """The paced writer: one record per period, each stamped and timed; figures in the status."""
    import time

    import numpy as np

    from controller.stream import StreamWriter
    from controller.wire import empty_records

    n = max(2, round(cfg.seconds * cfg.rate_hz))
    period_ns = round(1e9 / cfg.rate_hz)
    cost_ns = np.zeros(n, np.int64)
    late_ns = np.zeros(n, np.int64)
    empty_ns = np.zeros(n, np.int64)
    rec = empty_records(1)
    scratch = np.zeros(64)
    work_ns = round(cfg.work_us * 1e3)
    with StreamWriter(name, capacity=cfg.capacity) as writer:
        writer.set_status({"state": "running"})
        time.sleep(0.2)  # let the reader attach before the clock starts
        t0 = time.monotonic_ns()
        for k in range(n):
            due = t0 + k * period_ns
            wait = due - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)
            if work_ns:
                _work(rec, scratch, work_ns)
            if k % 2:
                c0 = time.perf_counter_ns()
                _empty(rec)
                empty_ns[k] = time.perf_counter_ns() - c0
            rec["seq"] = k
            now = time.monotonic_ns()
            late_ns[k] = now - due
            rec["t_s"] = now * 1e-9
            c0 = time.perf_counter_ns()
            writer.write(rec)
            cost_ns[k] = time.perf_counter_ns() - c0
        writer.set_status(
            {
                "state": "done",
                "written": writer.written,
                "write_us": _percentiles(cost_ns[0::2] / 1e3, 3),
                "empty_call_us": _percentiles(empty_ns[1::2] / 1e3, 3),
                "late_ms": _percentiles(late_ns / 1e6, 3),
            }
        )


def _empty(rec: Any) -> None:
    """Nothing: its timed call is the floor a write's cost sits on."""


def _work(rec: Any, scratch: Any, work_ns: int) -> None:
    """Small numpy operations and record-field stores for work_ns, as a loop cycle would do."""
    import time

    end = time.perf_counter_ns() + work_ns
    while time.perf_counter_ns() < end:
        scratch *= 0.5
        scratch += 1.0
        rec["x_m"] = scratch[0]
        rec["f_h_n"] = scratch[1]
        rec["label"] = 1
