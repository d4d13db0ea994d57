"""The franka-sim test robot as a process on a loopback address of its own, for
`phrilab bench loop --robot franka-sim` and the franka tests.

    with FrankaSim.start() as sim:          # creates the environment first if it is missing
        robot = FrankaRobot(parse_franka_url(sim.url))

libfranka always uses TCP port 1337, so each simulator binds its own 127.x.y.1 address (any
127.0.0.0/8 address is loopback): two test runs on one machine do not meet. The environment
is `$PHRILAB_FRANKA_SIM_VENV`, else `.venv-franka-sim` beside the repository
(scripts/franka-sim-env.sh makes it).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from types import TracebackType
from typing import Any

REPO = Path(__file__).resolve().parent.parent
FCI_PORT = 1337
JOINT_SCALE = 3.0
"""franka-sim's joint-side limits on Cartesian motions, times this: it differences the IK of
each command three times over 1 ms against the measured pose, and on a CPU-starved machine
the physics steps irregularly between states (docs/robots.md, "The test robot")."""


def venv_dir() -> Path:
    return Path(os.environ.get("PHRILAB_FRANKA_SIM_VENV", REPO / ".venv-franka-sim"))


def ensure_env() -> Path:
    """The franka-sim environment, made (pinned, from the registry) if missing; its dir."""
    script = REPO / "scripts" / "franka-sim-env.sh"
    subprocess.run(["bash", str(script), str(venv_dir())], check=True)
    return venv_dir()


def free_loopback() -> str:
    """A 127.x.y.1 address whose TCP port 1337 nobody holds."""
    base = os.getpid() * 7919
    for i in range(200):
        n = (base + i * 104729) % 60000
        host = f"127.{100 + n // 250 % 150}.{n % 250 + 1}.1"
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, FCI_PORT))
            except OSError:
                continue
        return host
    raise RuntimeError("no free loopback address for franka-sim")


class FrankaSim:
    """One franka-sim server: motion limits enforced as the FCI does (the joint-side ones times
    `joint_scale`), communication constraints (20 lost commands in a row abort the motion)
    unless `comm_constraints` is False. `kill()` is SIGKILL (a robot that vanishes); `stop()`
    is a clean stop."""

    def __init__(
        self,
        host: str,
        log_path: Path,
        comm_constraints: bool = True,
        joint_scale: float = JOINT_SCALE,
    ) -> None:
        self.host = host
        self.log_path = log_path
        self.comm_constraints = comm_constraints
        self.joint_scale = joint_scale
        self.proc: subprocess.Popen[bytes] | None = None

    @classmethod
    def start(cls, host: str | None = None, log_dir: Path | None = None, **kw: Any) -> FrankaSim:
        venv = ensure_env()
        host = host or free_loopback()
        log_dir = log_dir or Path(os.environ.get("TMPDIR", "/tmp"))
        sim = cls(host, log_dir / f"franka-sim-{host}.log", **kw)
        sim.launch(venv)
        return sim

    @property
    def url(self) -> str:
        return f"franka://{self.host}"

    def launch(self, venv: Path | None = None) -> None:
        """Start the server and wait until it accepts connections (RuntimeError after 60 s)."""
        venv = venv or venv_dir()
        env = {**os.environ, "FR3_MJCF": str(venv / "fr3.xml"), "PYTHONPATH": ""}
        argv = [str(venv / "bin" / "python"), str(REPO / "scripts" / "franka_sim_server.py")]
        argv += ["--host", self.host, "--joint-discontinuity-scale", repr(self.joint_scale)]
        argv += ["--enforce-motion-limits"]
        argv += ["--enforce-comm-constraints"] if self.comm_constraints else []
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(argv, stdout=log, stderr=log, env=env)
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"franka-sim exited: {self.log_text()[-2000:]}")
            with contextlib.suppress(OSError), socket.create_connection((self.host, FCI_PORT), 0.2):
                time.sleep(0.2)  # its accept loop hands the probe back before a real client
                return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"franka-sim did not listen within 60 s: {self.log_text()[-2000:]}")

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        proc = self.proc
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def __enter__(self) -> FrankaSim:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
