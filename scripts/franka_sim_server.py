"""Run franka-sim's single-arm server on one address (its own CLI binds every interface).

    FR3_MJCF=.venv-franka-sim/fr3.xml .venv-franka-sim/bin/python scripts/franka_sim_server.py \
        --host 127.0.0.1 --enforce-motion-limits --enforce-comm-constraints

Run with the franka-sim environment's Python (scripts/franka-sim-env.sh makes it). libfranka
always connects to TCP port 1337, so two simulators on one machine need two addresses: any
127.0.0.0/8 address is loopback. SIGTERM and SIGINT stop it cleanly. The IK damping
option is the one change to franka-sim itself (see docs/robots.md, "The test robot").
"""

from __future__ import annotations

import argparse
import functools
import logging
import signal
import sys


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (TCP 1337, UDP)")
    parser.add_argument(
        "--enforce-motion-limits",
        action="store_true",
        help="abort a motion whose command breaks the FCI's limits (a reflex), as the FCI does",
    )
    parser.add_argument(
        "--enforce-comm-constraints",
        action="store_true",
        help="abort a motion after 20 lost commands in a row, as the FCI does",
    )
    parser.add_argument(
        "--ik-damping",
        type=float,
        default=0.01,
        help="damping of franka-sim's Cartesian IK (its default 0.05 loses 4-14 %% of the "
        "commanded speed near the ready pose; the real robot loses none)",
    )
    parser.add_argument(
        "--joint-discontinuity-scale",
        type=float,
        default=1.0,
        help="multiply the joint-side limits of Cartesian motions (1.0: the FCI's; see "
        "docs/robots.md for why the tests use more on a loaded machine)",
    )
    args = parser.parse_args()
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from franka_sim import FrankaSimServer, cartesian_ik, mujoco_franka_sim

    # The sim's damped-least-squares IK is looked up in its module at every physics step.
    mujoco_franka_sim.resolved_rate = functools.partial(
        cartesian_ik.resolved_rate, damping=args.ik_damping
    )

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    server = FrankaSimServer(
        host=args.host,
        enable_gripper=False,
        enforce_comm_constraints=args.enforce_comm_constraints,
        enforce_motion_limits=args.enforce_motion_limits,
        joint_discontinuity_scale=args.joint_discontinuity_scale,
    )
    print(f"franka-sim listening on {args.host}:1337", flush=True)
    try:
        server.start()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
