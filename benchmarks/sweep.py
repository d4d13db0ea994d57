"""`phrilab bench sweep`: sweep throughput (cells per minute) on the local pool and on a local
Ray instance for the same spec, and the overhead Ray adds per task.

    phrilab bench sweep --json
    phrilab bench sweep --cells 8 --draws 2 --participants 2 --cpus 2

The spec: `--cells` values of rpm (2000-6000) over tiny studies (fast profile, C1 and C3 once
each, `--participants`), `--draws` per cell. Each engine runs it into its own new folder
(nothing resumed); Ray's start-up is timed apart from the sweep. The overhead per task:
a no-op task's round trip (one at a time, and many in flight), and for one cell the Ray
task's wall time (submit to result) less the same simulation's time inside the task, as
the instance's first task (cold: its worker imports phrilab) and again (warm).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cells", type=int, default=4, help="rpm values in the grid")
    parser.add_argument("--draws", type=int, default=2)
    parser.add_argument("--participants", type=int, default=1)
    parser.add_argument("--cpus", type=int, default=0, help="workers for both (0: all CPUs)")
    parser.add_argument("--json", action="store_true")


def _timed_cell(spec: Any, draws: int) -> tuple[float, list[dict[str, Any]]]:
    from analysis.sweep import simulate_cell

    t0 = time.perf_counter()
    summaries = simulate_cell(spec, draws)
    return time.perf_counter() - t0, summaries


def _noop() -> None:
    return None


def run(args: argparse.Namespace) -> int:
    import ray

    from analysis.sweep import parse_sweep, run_sweep

    if args.cells < 1 or args.draws < 1 or args.participants < 1:
        raise SystemExit("--cells, --draws and --participants must be >= 1")
    cpus = args.cpus or os.cpu_count() or 1
    rpms = [2000.0 + 4000.0 * i / max(args.cells - 1, 1) for i in range(args.cells)]
    sweep = parse_sweep(
        {
            "draws": args.draws,
            "base": {
                "participants": args.participants,
                "reps": 1,
                "conditions": ["C1", "C3"],
                "profile": "fast",
                "surface": 0.05,
            },
            "vary": {"rpm": rpms},
        }
    )
    out: dict[str, Any] = {"cells": args.cells, "draws": args.draws, "cpus": cpus}
    out["load_average_before"] = os.getloadavg()[0]  # the host's: other work shares the CPUs
    with tempfile.TemporaryDirectory(prefix="phrilab-bench-sweep-") as tmp:
        t0 = time.perf_counter()
        local = run_sweep(sweep, Path(tmp) / "local", "local", jobs=cpus)
        out["local_wall_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        out["ray_start_s"] = time.perf_counter() - t0
        try:
            cell = sweep.cells[0]
            task = ray.remote(num_cpus=1)(_timed_cell)
            # Cold: the first task of this instance (its worker has not imported phrilab yet).
            for label in ("cold", "warm"):
                t0 = time.perf_counter()
                inside, _ = ray.get(task.remote(cell.spec, cell.draws))
                out[f"cell_overhead_{label}_s"] = time.perf_counter() - t0 - inside
            out["cell_compute_s"] = inside
            t0 = time.perf_counter()
            on_ray = run_sweep(sweep, Path(tmp) / "ray", "ray")
            out["ray_wall_s"] = time.perf_counter() - t0
            out["same_numbers"] = local["cells"] == on_ray["cells"]
            noop = ray.remote(num_cpus=1)(_noop)
            ray.get(noop.remote())
            t0 = time.perf_counter()
            for _ in range(50):
                ray.get(noop.remote())
            out["noop_round_trip_ms"] = (time.perf_counter() - t0) / 50 * 1e3
            t0 = time.perf_counter()
            ray.get([noop.remote() for _ in range(500)])
            out["noop_in_flight_ms"] = (time.perf_counter() - t0) / 500 * 1e3
        finally:
            ray.shutdown()
    out["load_average_after"] = os.getloadavg()[0]
    out["local_cells_per_min"] = args.cells / out["local_wall_s"] * 60
    out["ray_cells_per_min"] = args.cells / out["ray_wall_s"] * 60
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"{args.cells} cells x {args.draws} draws ({args.participants} participant(s), C1+C3), "
        f"{cpus} CPUs; same numbers on both: {out['same_numbers']}; load average "
        f"{out['load_average_before']:.1f} before, {out['load_average_after']:.1f} after\n"
        f"  local: {out['local_cells_per_min']:.1f} cells/min ({out['local_wall_s']:.1f} s)\n"
        f"  ray:   {out['ray_cells_per_min']:.1f} cells/min ({out['ray_wall_s']:.1f} s; "
        f"start-up {out['ray_start_s']:.1f} s apart)\n"
        f"  ray per task: no-op round trip {out['noop_round_trip_ms']:.2f} ms "
        f"({out['noop_in_flight_ms']:.2f} ms each with 500 in flight); one cell "
        f"({out['cell_compute_s']:.1f} s of simulation) +{out['cell_overhead_cold_s']:.2f} s "
        f"on a fresh worker, +{out['cell_overhead_warm_s']:.3f} s on a warm one"
    )
    return 0
