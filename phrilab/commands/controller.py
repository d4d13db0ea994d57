"""`phrilab controller`: the real-time controller process.

    phrilab controller --robot sim --rate 500 --data-dir data
    phrilab controller --robot udp://127.0.0.1:30200 --rate 500 --data-dir data
    phrilab controller --robot franka://172.16.0.2 --rate 1000 --sensors netft://10.0.0.11,10.0.0.12
    phrilab controller --robot sim --time-scale 5 --sim-participant fast --data-dir /tmp/d

It streams every cycle to shared memory, logs every trial to DATA/trials/, and takes
commands from the server over DATA/controller.sock (key in DATA/controller.key).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from controller.process import ControllerConfig, run_controller


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--robot",
        default="sim",
        help="sim, udp://HOST:PORT (a robot peer) or franka://HOST (docs/robots.md)",
    )
    parser.add_argument(
        "--sensors", default="sim", help="sim (in the robot's state) or netft://HOST_INT,HOST_H"
    )
    parser.add_argument("--rate", type=float, default=500.0, help="loop rate: 500 or 1000 Hz")
    parser.add_argument("--data-dir", type=Path, default=Path("data"))
    parser.add_argument("--time-scale", type=float, default=1.0, help="sim robot: run faster")
    parser.add_argument("--sim-material", default="plywood")
    parser.add_argument("--sim-participant", default="population", help="population or fast")
    parser.add_argument("--sim-seed", type=int, default=1)
    parser.add_argument("--sim-surface", type=float, default=0.20, help="surface distance, m")
    parser.add_argument("--no-realtime", action="store_true", help="do not ask the OS for RT")
    parser.add_argument(
        "--no-warm", action="store_true", help="no classifier dry run before each cycle"
    )
    parser.add_argument("--cycles", type=int, default=0, help="stop after N cycles (0: never)")


def run(args: argparse.Namespace) -> int:
    cfg = ControllerConfig(
        data_dir=args.data_dir,
        robot=args.robot,
        sensors=args.sensors,
        rate_hz=args.rate,
        time_scale=args.time_scale,
        sim_material=args.sim_material,
        sim_participant=args.sim_participant,
        sim_seed=args.sim_seed,
        sim_surface_m=args.sim_surface,
        realtime=not args.no_realtime,
        warm_cache=not args.no_warm,
        max_cycles=args.cycles,
    )
    return run_controller(cfg, log=lambda m: print(m, file=sys.stderr, flush=True))
