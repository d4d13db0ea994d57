"""`phrilab sim-robot`: the simulated robot as a UDP peer process (docs/robot-protocol.md).

    phrilab sim-robot --listen 127.0.0.1:7600 --rate 500
    phrilab sim-robot --listen 127.0.0.1:7600 --rate 1000 --material cardboard --rpm 4500 \\
        --participant population --seed 3 --surface 0.15 --netft 49152,49153 --realtime

The controller connects with `--robot udp://127.0.0.1:7600` (and, with --netft, reads forces
through `--sensors netft://127.0.0.1:49152,127.0.0.1:49153`). Port 0 picks a free port; the
start line shows the ports bound. Stops cleanly on Ctrl-C or SIGTERM, printing its statistics.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import time
from types import FrameType

from controller.drivers.sim import PARTICIPANTS, SimRobotConfig
from controller.endpoints import parse_host_port
from controller.errors import InputError
from controller.realtime import release_realtime, request_realtime
from controller.sim.peer import PeerConfig, RobotPeer


def configure(parser: argparse.ArgumentParser) -> None:
    d = PeerConfig()
    r = SimRobotConfig()
    parser.add_argument(
        "--listen", default="127.0.0.1:7600", metavar="HOST:PORT", help="robot socket (port 0: any)"
    )
    parser.add_argument("--rate", type=float, default=d.rate_hz, metavar="HZ", help="cycle rate")
    parser.add_argument("--material", default=r.material, metavar="NAME|FILE")
    parser.add_argument("--rpm", type=float, default=r.rpm, help="spindle speed")
    parser.add_argument("--participant", choices=PARTICIPANTS, default=r.participant)
    parser.add_argument("--seed", type=int, default=r.seed)
    parser.add_argument(
        "--surface",
        type=float,
        default=r.surface_m,
        metavar="M",
        help="workpiece surface position along X, m",
    )
    parser.add_argument(
        "--netft",
        metavar="PORT_INT,PORT_H",
        help="also emulate the interaction and human Net F/T boxes on these UDP ports",
    )
    parser.add_argument(
        "--watchdog",
        type=int,
        default=d.watchdog_cycles,
        metavar="CYCLES",
        help="cycles without a command before the robot faults and brakes",
    )
    parser.add_argument(
        "--brake",
        type=float,
        default=d.brake_mps2,
        metavar="M/S2",
        help="deceleration of the robot's own stop",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="ask for SCHED_FIFO, locked memory and one CPU (the first; the controller takes "
        "the last)",
    )


def _netft_ports(text: str) -> tuple[int, int]:
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError(f"--netft {text!r}: expected two ports PORT_INT,PORT_H")
    return (int(parts[0]), int(parts[1]))


def build_config(args: argparse.Namespace) -> PeerConfig:
    host, port = parse_host_port(args.listen, f"--listen {args.listen!r}", allow_port_zero=True)
    robot = SimRobotConfig(
        rate_hz=args.rate,
        material=args.material,
        rpm=args.rpm,
        surface_m=args.surface,
        participant=args.participant,
        seed=args.seed,
    )
    return PeerConfig(
        host=host,
        port=port,
        rate_hz=args.rate,
        robot=robot,
        netft_ports=None if args.netft is None else _netft_ports(args.netft),
        watchdog_cycles=args.watchdog,
        brake_mps2=args.brake,
    )


def run(args: argparse.Namespace) -> int:
    config = build_config(args)
    stopping: list[int] = []

    def stop(signum: int, frame: FrameType | None) -> None:
        stopping.append(signum)

    peer = RobotPeer(config)
    with peer:
        previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            host, port = peer.address
            rc = config.robot
            line = (
                f"sim-robot listening on udp://{host}:{port} at {config.rate_hz:g} Hz "
                f"({rc.material}, {rc.rpm:g} rpm, participant {rc.participant} seed {rc.seed}, "
                f"surface {rc.surface_m:g} m, watchdog {config.watchdog_cycles} cycles)"
            )
            boxes = peer.netft_addresses
            if boxes is not None:
                line += f"; Net F/T interaction {boxes[0][1]}, human {boxes[1][1]}"
            if args.realtime:
                # The last CPU, the controller loop's: the two real-time loops take turns
                # (each sleeps 85 % of a period), and the other CPU's kernel work (fsync,
                # sockets of the server) no longer delays the peer's states by 5-20 ms.
                # No polling idle of its own: it stands in for the robot's computer, and on
                # a VM a second polling vCPU makes the host take both away more often
                # (measured: docs/architecture.md).
                granted = request_realtime(cpu=max(os.sched_getaffinity(0)), poll_idle=False)
                line += "; realtime " + ", ".join(f"{k} {v}" for k, v in granted.items())
            else:
                gc.collect()
                gc.freeze()  # startup objects out of the collector's way: no long pauses later
            print(line, flush=True)
            t0 = time.monotonic()
            stats = peer.run(should_stop=lambda: bool(stopping))
            wall_s = time.monotonic() - t0
        finally:
            if args.realtime:
                release_realtime()
            for s, handler in previous.items():
                signal.signal(s, handler)
    print(
        f"sim-robot stopped after {stats.cycles} cycles in {wall_s:.1f} s: "
        f"{peer.timing().line()}; {stats.states_sent} states sent, {stats.commands} commands, "
        f"{stats.late_commands} late, {stats.watchdog_faults} watchdog faults, "
        f"{stats.slips} slips",
        flush=True,
    )
    print(f"sim-robot stats: {stats.as_dict()}", file=sys.stderr, flush=True)
    return 0
