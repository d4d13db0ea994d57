"""`phrilab serve`: the station: database migrations, the supervised controller process, the
recorder and the HTTP/WebSocket server, until Ctrl-C (the controller stops safely first).

    phrilab serve
    phrilab serve --port 8000 --data-dir data --robot sim --sim-participant fast --time-scale 4
    phrilab serve --robot udp://192.168.0.10:30200 --rate 1000 --host 0.0.0.0
    PHRILAB_OPERATOR_TOKEN=secret phrilab serve --database-url postgresql://lab@db/phrilab

Settings come from flags, then PHRILAB_* variables, then a .env file (server.settings).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, help="HTTP port (default 8000)")
    parser.add_argument("--database-url", help="SQLAlchemy URL (default DATA_DIR/phrilab.db)")
    parser.add_argument("--data-dir", type=Path, help="database, trial logs, models (./data)")
    parser.add_argument(
        "--robot",
        help="sim (default), udp://HOST:PORT (a robot peer) or franka://HOST (docs/robots.md)",
    )
    parser.add_argument("--sensors", help="sim (default) or netft://HOST_INT,HOST_H")
    parser.add_argument("--rate", type=int, help="control-loop rate, Hz: 500 (default) or 1000")
    sim = parser.add_argument_group("simulated robot")
    sim.add_argument("--sim-participant", default="population", help="population or fast")
    sim.add_argument("--sim-material", default="plywood")
    sim.add_argument("--sim-seed", type=int, default=1)
    sim.add_argument("--time-scale", type=float, default=1.0, help="run the simulation faster")
    parser.add_argument(
        "--no-realtime", action="store_true", help="controller: do not ask the OS for RT"
    )
    parser.add_argument(
        "--no-controller", action="store_true", help="do not start a controller (API only)"
    )
    parser.add_argument("--station", help="this station's name (default: the host name)")
    parser.add_argument("--viser-port", type=int, help="live view port (default 8080)")
    parser.add_argument("--no-liveview", action="store_true", help="do not run the live view")
    parser.add_argument("--verbose", "-v", action="store_true", help="log HTTP and debug lines")


def run(args: argparse.Namespace) -> int:
    from server.settings import get_settings

    settings = get_settings(
        host=args.host,
        port=args.port,
        database_url=args.database_url,
        data_dir=args.data_dir,
        robot=args.robot,
        sensors=args.sensors,
        rate_hz=args.rate,
        viser_port=args.viser_port,
    )
    from server.serve import ServeInfo, serve
    from server.station import ServerOptions

    options = ServerOptions(
        controller=not args.no_controller,
        time_scale=args.time_scale,
        sim_participant=args.sim_participant,
        sim_material=args.sim_material,
        sim_seed=args.sim_seed,
        realtime=not args.no_realtime,
        liveview=not args.no_liveview,
        **({"station": args.station} if args.station else {}),
    )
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
