"""`phrilab controller`: the real-time controller process.

    phrilab controller --robot sim --rate 500 --data-dir data
    phrilab controller --robot udp://127.0.0.1:30200 --rate 500 --data-dir data
    phrilab controller --robot franka://172.16.0.2 --rate 1000 --sensors netft://10.0.0.11,10.0.0.12
    phrilab controller --robot sim --time-scale 5 --sim-participant fast --data-dir /tmp/d
    phrilab controller --config station.json --rate 1000     # a config file (controller.config)

It streams every cycle to shared memory, logs every trial to DATA/trials/, and takes
commands from the server over DATA/controller.sock (key in DATA/controller.key). Flags given
override the config file's values.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from controller.config import ControllerConfig, load_config

_D = ControllerConfig()

# flag dest -> (config field, nested section or None)
_FLAGS = {
    "robot": ("robot", None),
    "sensors": ("sensors", None),
    "rate": ("rate_hz", None),
    "data_dir": ("data_dir", None),
    "time_scale": ("time_scale", None),
    "sim_material": ("material", "sim"),
    "sim_participant": ("participant", "sim"),
    "sim_seed": ("seed", "sim"),
    "sim_surface": ("surface_m", "sim"),
    "cycles": ("max_cycles", None),
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="a controller config file (JSON)")
    parser.add_argument(
        "--robot",
        help=f"sim, udp://HOST:PORT (a robot peer) or franka://HOST (docs/robots.md); {_D.robot}",
    )
    parser.add_argument(
        "--sensors", help=f"sim (in the robot's state) or netft://HOST_INT,HOST_H; {_D.sensors}"
    )
    parser.add_argument("--rate", type=float, help=f"loop rate: 500 or 1000 Hz; {_D.rate_hz:g}")
    parser.add_argument("--data-dir", type=Path, help=f"data directory; {_D.data_dir}")
    parser.add_argument(
        "--time-scale", type=float, help=f"sim robot: run faster; {_D.time_scale:g}"
    )
    parser.add_argument("--sim-material", help=f"material name or file; {_D.sim.material}")
    parser.add_argument("--sim-participant", help=f"population or fast; {_D.sim.participant}")
    parser.add_argument("--sim-seed", type=int, help=f"participant draw; {_D.sim.seed}")
    parser.add_argument(
        "--sim-surface", type=float, help=f"surface distance, m; {_D.sim.surface_m:g}"
    )
    parser.add_argument(
        "--no-realtime", action="store_true", default=None, help="do not ask the OS for RT"
    )
    parser.add_argument(
        "--no-warm",
        action="store_true",
        default=None,
        help="no classifier dry run before each cycle",
    )
    parser.add_argument("--cycles", type=int, help="stop after N cycles (0: never)")


def build_config(args: argparse.Namespace) -> ControllerConfig:
    """The config file's (or the defaults'), with every flag given on top."""
    base = load_config(args.config) if args.config is not None else ControllerConfig()
    top: dict[str, Any] = {}
    sim: dict[str, Any] = {}
    for dest, (name, section) in _FLAGS.items():
        value = getattr(args, dest)
        if value is not None:
            (sim if section == "sim" else top)[name] = value
    if args.no_realtime:
        top["realtime"] = False
    if args.no_warm:
        top["warm_cache"] = False
    return dataclasses.replace(base, **top, sim=dataclasses.replace(base.sim, **sim))


def run(args: argparse.Namespace) -> int:
    from controller.process import run_controller

    cfg = build_config(args)
    return run_controller(cfg, log=lambda m: print(m, file=sys.stderr, flush=True))
