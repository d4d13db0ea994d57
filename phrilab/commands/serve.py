"""`phrilab serve`: the station: database migrations, the supervised controller process, the
recorder and the HTTP/WebSocket server, until Ctrl-C (the controller stops safely first).

    phrilab serve
    phrilab serve --port 8000 --data-dir data --robot sim --sim-participant fast --time-scale 4
    phrilab serve --robot udp://192.168.0.10:30200 --rate 1000 --host 0.0.0.0 --v-max 0.2
    PHRILAB_OPERATOR_TOKEN=secret phrilab serve --database-url postgresql://lab@db/phrilab
    PHRILAB_SAFETY__F_MAX_N=100 PHRILAB_TRIAL__TIMEOUT_S=60 phrilab serve

Settings come from flags, then PHRILAB_* variables, then a .env file (server.settings); every
setting has a variable, the common ones a flag (docs/server.md, "Configuration").
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any, NamedTuple

from controller.drivers.sim import PARTICIPANTS


class Flag(NamedTuple):
    """A flag of `phrilab serve` that sets one setting (server.settings, by dotted path)."""

    flag: str
    path: str
    type: type
    help: str


FLAGS = (
    Flag("--host", "host", str, "address to bind (127.0.0.1: this machine only)"),
    Flag("--port", "port", int, "HTTP port"),
    Flag("--viser-port", "viser_port", int, "live view port"),
    Flag("--database-url", "database_url", str, "SQLAlchemy URL (empty: DATA_DIR/phrilab.db)"),
    Flag("--data-dir", "data_dir", Path, "database, trial logs, models, controller config"),
    Flag("--station", "station", str, "this station's name (sessions record it)"),
    Flag("--robot", "robot", str, "sim, udp://HOST:PORT (a robot peer) or franka://HOST"),
    Flag("--sensors", "sensors", str, "sim or netft://HOST_INT,HOST_H"),
    Flag("--rate", "rate_hz", int, "control-loop rate, Hz: 500 or 1000"),
    Flag("--time-scale", "time_scale", float, "sim robot: run this much faster than real time"),
    Flag("--sim-participant", "sim.participant", str, f"participant: {', '.join(PARTICIPANTS)}"),
    Flag("--sim-material", "sim.material", str, "workpiece: a material name or file"),
    Flag("--sim-seed", "sim.seed", int, "the population participant's draw"),
    Flag("--sim-surface", "sim.surface_m", float, "workpiece surface along X, m"),
    Flag("--sim-rpm", "sim.rpm", float, "spindle speed, rev/min"),
    Flag("--v-max", "safety.v_max_mps", float, "velocity limit, m/s"),
    Flag("--a-max", "safety.a_max_mps2", float, "acceleration limit, m/s^2"),
    Flag("--f-max", "safety.f_max_n", float, "force limit (either sensor), N: a latched stop"),
    Flag("--x-min", "safety.x_min_m", float, "workspace along X, lower end, m"),
    Flag("--x-max", "safety.x_max_m", float, "workspace along X, upper end, m"),
)
"""Flag -> setting. `--no-realtime` sets `realtime` false; the others below are not settings."""


def _dest(flag: Flag) -> str:
    return flag.flag.lstrip("-").replace("-", "_")


def configure(parser: argparse.ArgumentParser) -> None:
    from server.settings import env_var, setting_default

    groups = {
        "": parser,
        "sim": parser.add_argument_group("simulated robot"),
        "safety": parser.add_argument_group("safety limits"),
    }
    for f in FLAGS:
        default = setting_default(f.path) if f.path != "station" else "the host name"
        shown = repr(default) if default == "" else f"{default:g}" if f.type is float else default
        groups[f.path.partition(".")[0] if "." in f.path else ""].add_argument(
            f.flag,
            dest=_dest(f),
            type=f.type,
            help=f"{f.help} ({env_var(f.path)}; default {shown})",
        )
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="the controller and the prompt path do not ask the OS for RT (PHRILAB_REALTIME)",
    )
    parser.add_argument(
        "--no-controller", action="store_true", help="do not start a controller (API only)"
    )
    parser.add_argument("--no-liveview", action="store_true", help="do not run the live view")
    parser.add_argument("--verbose", "-v", action="store_true", help="log HTTP and debug lines")


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The settings the flags given set, nested as server.settings.get_settings takes them."""
    from server.settings import nested

    given: dict[str, object] = {
        f.path: getattr(args, _dest(f)) for f in FLAGS if getattr(args, _dest(f)) is not None
    }
    if args.no_realtime:
        given["realtime"] = False
    return nested(given)


def run(args: argparse.Namespace) -> int:
    from server.settings import get_settings

    settings = get_settings(**overrides(args))
    from server.serve import ServeInfo, serve
    from server.station import ServerOptions

    options = ServerOptions(controller=not args.no_controller, liveview=not args.no_liveview)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="phrilab serve: %(message)s",
        stream=sys.stderr,
    )
    logging.getLogger("phrilab").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    logging.getLogger("alembic").setLevel(logging.WARNING)

    def announce(info: ServeInfo) -> None:
        print(
            f"phrilab serve: station {info.station}, database {info.database} "
            f"(revision {info.revision})\n"
            f"  operator console  {info.console_url}\n"
            f"  API docs          {info.docs_url}  (Authorization: Bearer {info.token})\n"
            f"  prompt page       {info.prompt_url}\n"
            f"  live view         {info.liveview_url or 'not running'}\n"
            f"  controller        {info.controller}\n"
            "Ctrl-C stops the controller safely, then the server.",
            flush=True,
        )

    code = serve(
        settings, options, announce=announce, log_level="info" if args.verbose else "warning"
    )
    print("phrilab serve: stopped", flush=True)
    return code
