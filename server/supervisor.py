"""The controller process, supervised: started, watched, restarted when it dies, stopped safely.

    sup = Supervisor(ControllerLaunch(controller_config(get_settings(time_scale=4))),
                     on_exit=lambda why: ..., on_start=lambda pid: ...)
    sup.start()                 # writes DATA/controller.json, spawns `phrilab controller
                                # --config DATA/controller.json` in a watch thread, waits for it
    sup.wait_ready(20.0)
    link = ControllerLink(data_dir, sup)
    link.request("status")      # ControllerUnavailable (down) or ControllerRefused (said no)
    sup.stop()                  # `shutdown` command (robot to a safe stop), then wait, TERM, KILL

The controller runs in its own session (a Ctrl-C in the terminal reaches only the server,
which then stops the controller first) with PR_SET_PDEATHSIG: if the server dies, even by
kill -9, the kernel sends the controller SIGTERM and it stops the robot and finishes its trial
log. If a live controller already serves the data directory (started by hand), it is used
as it is (state `external`) and only replaced once it stops.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import IO, Any

from controller.channel import ChannelClient, ChannelError, ChannelUnavailable, CommandError
from controller.config import ControllerConfig, save_config
from controller.errors import PhrilabError

SECRET_VARIABLES = frozenset({"PHRILAB_OPERATOR_TOKEN", "PHRILAB_DATABASE_URL"})
"""Variables never handed to the controller: it needs neither the operator token nor the
database (its configuration comes as DATA/controller.json)."""

log = logging.getLogger("phrilab.server.supervisor")

# Runs in the child before the controller: die with the parent, then become the controller.
_SHIM = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)\n"  # PDEATHSIG
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(3)\n"  # the parent died before prctl took effect
    "os.execv(sys.argv[2], sys.argv[2:])\n"
)

BACKOFF_S = (0.5, 1.0, 2.0, 5.0, 10.0)
"""Waits before successive restarts; back to the first after a run of STABLE_S."""
STABLE_S = 30.0
READY_TIMEOUT_S = 20.0
CONFIG_FILE = "controller.json"
"""The controller's configuration, in the data directory (written before each start)."""


class ControllerUnavailable(PhrilabError):
    """The controller cannot be reached (not running, restarting, channel failed)."""


class ControllerRefused(PhrilabError):
    """The controller answered and refused the request; the message is its reason."""


class SupervisorState(StrEnum):
    DISABLED = "disabled"  # no controller is managed (API-only server)
    STARTING = "starting"
    RUNNING = "running"
    RESTARTING = "restarting"  # died; waiting for the next start
    STOPPING = "stopping"
    STOPPED = "stopped"
    FAILED = "failed"  # could not start; retrying
    EXTERNAL = "external"  # a controller we did not start serves the data dir


@dataclass(frozen=True)
class ControllerLaunch:
    """How to start the controller process: its configuration, handed over as a file
    (DATA/controller.json, only its owner may read it), and `phrilab controller --config FILE`."""

    config: ControllerConfig
    """What the controller runs with (server.settings.controller_config builds it)."""

    @property
    def data_dir(self) -> Path:
        return Path(self.config.data_dir)

    @property
    def config_path(self) -> Path:
        return self.data_dir / CONFIG_FILE

    @property
    def log_path(self) -> Path:
        return self.data_dir / "logs" / "controller.log"

    def write_config(self) -> Path:
        """Write the config file (mode 0600, replaced whole); its path."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        save_config(self.config, self.config_path, mode=0o600)
        return self.config_path

    def controller_argv(self) -> list[str]:
        return [sys.executable, "-m", "phrilab", "controller", "--config", str(self.config_path)]

    def argv(self, parent_pid: int) -> list[str]:
        """The full command: the death-signal shim, then the controller."""
        return [sys.executable, "-c", _SHIM, str(parent_pid), *self.controller_argv()]


def ping(data_dir: Path, timeout_s: float = 1.0) -> bool:
    """Whether a controller answers on the data dir's channel."""
    client = ChannelClient(data_dir, timeout_s=timeout_s)  # connects on the request
    try:
        return client.answers()
    finally:
        client.close()


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class Supervisor:
    """Starts, watches and restarts the controller process (one watch thread)."""

    def __init__(
        self,
        launch: ControllerLaunch,
        *,
        on_start: Callable[[int], None] | None = None,
        on_exit: Callable[[str], None] | None = None,
        restart: bool = True,
        ready_timeout_s: float = READY_TIMEOUT_S,
    ) -> None:
        self.launch = launch
        self.data_dir = launch.data_dir
        self._on_start = on_start or (lambda pid: None)
        self._on_exit = on_exit or (lambda why: None)
        self._restart = restart
        self._ready_timeout_s = ready_timeout_s
        self._proc: subprocess.Popen[bytes] | None = None
        self._log_file: IO[bytes] | None = None
        self._state = SupervisorState.STOPPED
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._stopped = threading.Event()
        self._stop_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._restart_now = threading.Event()
        self.restarts = 0
        self.started_at: datetime | None = None
        self.last_exit: str | None = None
        self.last_error: str | None = None

    # ------------------------------------------------------------------ public

    @property
    def state(self) -> SupervisorState:
        return self._state

    @property
    def pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None and proc.poll() is None else None

    @property
    def available(self) -> bool:
        """The controller is up (ours and ready, or an external one)."""
        return self._state in (SupervisorState.RUNNING, SupervisorState.EXTERNAL)

    def start(self) -> None:
        if self._thread is not None:
            return
        self._state = SupervisorState.STARTING
        self._thread = threading.Thread(target=self._watch, name="controller-supervisor")
        self._thread.daemon = True
        self._thread.start()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until the controller answers (True) or timeout_s passes (False)."""
        return self._ready.wait(timeout_s)

    def restart_controller(self) -> None:
        """Stop the controller (safely, like `stop`) and start a new one."""
        self._restart_now.set()
        self._shutdown_process(timeout_s=5.0)

    def stop(self, timeout_s: float = 8.0) -> None:
        """Controller to a safe stop (its `shutdown` command), then wait; SIGTERM, SIGKILL if it
        does not exit. Idempotent, callable from any thread; returns when it is down."""
        with self._stop_lock:
            if self._stopped.is_set():
                return
            self._stop.set()
            if self._state != SupervisorState.DISABLED:
                self._state = SupervisorState.STOPPING
            self._shutdown_process(timeout_s)
            if self._thread is not None:
                self._thread.join(timeout=2.0)
            self._close_log()
            self._state = SupervisorState.STOPPED
            self._stopped.set()

    def info(self) -> dict[str, Any]:
        return {
            "state": self._state.value,
            "pid": self.pid,
            "robot": self.launch.config.robot,
            "rate_hz": int(self.launch.config.rate_hz),
            "time_scale": self.launch.config.time_scale,
            "restarts": self.restarts,
            "started_at": self.started_at.isoformat() if self.started_at else None,
            "last_exit": self.last_exit,
            "last_error": self.last_error,
            "log": str(self.launch.log_path),
        }

    # ------------------------------------------------------------------ watch thread

    def _watch(self) -> None:
        attempt = 0
        while not self._stop.is_set():
            if ping(self.data_dir):
                self._adopt_external()
                continue
            started = time.monotonic()
            ok = self._spawn()
            if ok:
                self._wait_exit()
            if self._stop.is_set():
                break
            why = (self.last_exit if ok else self.last_error) or "the controller stopped"
            self._ready.clear()
            if ok:
                self._on_exit(why)
            if not self._restart:
                self._state = SupervisorState.STOPPED
                break
            if self._restart_now.is_set():  # asked for: start again at once
                self._restart_now.clear()
                attempt, wait_s = 0, 0.0
            else:
                if time.monotonic() - started > STABLE_S:
                    attempt = 0
                wait_s = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
                attempt += 1
            self.restarts += 1
            self._state = SupervisorState.RESTARTING if ok else SupervisorState.FAILED
            log.warning("%s; starting the controller again in %.1f s", why, wait_s)
            self._stop.wait(wait_s)

    def _adopt_external(self) -> None:
        self._state = SupervisorState.EXTERNAL
        self._ready.set()
        log.warning("a controller already serves %s: using it (not supervised)", self.data_dir)
        misses = 0
        while not self._stop.wait(0.5):
            misses = 0 if ping(self.data_dir) else misses + 1
            if misses >= 3:
                self._ready.clear()
                self.last_exit = "the external controller stopped answering"
                self._on_exit(self.last_exit)
                return

    def _spawn(self) -> bool:
        """Start the process and wait until it answers; False if it could not start."""
        self._state = SupervisorState.STARTING
        path = self.launch.log_path
        try:
            self.launch.write_config()  # again each time: the file on disk is what runs
            path.parent.mkdir(parents=True, exist_ok=True)
            self._close_log()
            self._log_file = open(path, "ab")  # kept open while it runs
            self._log_file.write(
                f"--- {datetime.now(UTC).isoformat()} starting the controller\n".encode()
            )
            self._log_file.flush()
            env = {k: v for k, v in os.environ.items() if k not in SECRET_VARIABLES}
            env["PYTHONUNBUFFERED"] = "1"
            self._proc = subprocess.Popen(
                self.launch.argv(os.getpid()),
                stdin=subprocess.DEVNULL,
                stdout=self._log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # Ctrl-C reaches the server, which stops it first
                env=env,
            )
        except OSError as exc:
            self.last_error = f"could not start the controller: {exc}"
            log.error("%s", self.last_error)
            return False
        deadline = time.monotonic() + self._ready_timeout_s
        while not self._stop.is_set():
            code = self._proc.poll()
            if code is not None:
                self.last_error = f"controller {_exit_text(code)} at start-up: {self._log_tail()}"
                log.error("%s", self.last_error)
                return False
            if ping(self.data_dir, timeout_s=0.5):
                self._state = SupervisorState.RUNNING
                self.started_at = datetime.now(UTC)
                self.last_error = None
                self._ready.set()
                log.info("controller running (pid %d)", self._proc.pid)
                self._on_start(self._proc.pid)
                return True
            if time.monotonic() > deadline:
                self.last_error = f"controller did not answer within {self._ready_timeout_s:g} s"
                log.error("%s", self.last_error)
                self._kill()
                return False
            time.sleep(0.05)
        return False

    def _wait_exit(self) -> None:
        proc = self._proc
        assert proc is not None
        while not self._stop.is_set():
            code = proc.poll()
            if code is not None:
                planned = self._restart_now.is_set()
                self.last_exit = (
                    "restart"
                    if planned
                    else (
                        f"controller process {_exit_text(code)}"
                        + (f" ({tail})" if (tail := self._log_tail()) else "")
                    )
                )
                return
            time.sleep(0.05)

    def _shutdown_process(self, timeout_s: float) -> None:
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        try:
            with ChannelClient(self.data_dir, timeout_s=2.0) as client:
                client.request("shutdown")
        except (ChannelError, OSError, ValueError) as exc:
            log.warning("controller shutdown command failed (%s): terminating it", exc)
            proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
            return
        except subprocess.TimeoutExpired:
            log.warning("controller did not stop within %.0f s: SIGTERM", timeout_s)
        proc.terminate()
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            log.error("controller ignored SIGTERM: SIGKILL")
            self._kill()

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass

    def _log_tail(self, n_bytes: int = 600) -> str:
        """The controller's last log line, for exit reasons."""
        try:
            with open(self.launch.log_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - n_bytes))
                lines = f.read().decode("utf-8", "replace").strip().splitlines()
        except OSError:
            return ""
        lines = [line for line in lines if line.strip() and not line.startswith("---")]
        return lines[-1].strip() if lines else ""

    def _close_log(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None


class ControllerLink:
    """The server's command channel to the controller, shared by request handlers.

    Raises ControllerUnavailable when the controller cannot be reached and ControllerRefused
    with its reason when it says no. Requests that are safe to repeat are retried once over a
    fresh connection (the old one dies with each controller restart).
    """

    RETRY = frozenset({"ping", "status", "estop", "reset", "tare", "shutdown"})

    def __init__(
        self, data_dir: Path, supervisor: Supervisor | None, timeout_s: float = 3.0
    ) -> None:
        self.data_dir = Path(data_dir)
        self.supervisor = supervisor
        self._client = ChannelClient(self.data_dir, timeout_s=timeout_s)
        self._urgent = ChannelClient(self.data_dir, timeout_s=timeout_s)
        """A connection of its own for the e-stop: it never queues behind another request."""

    def reset(self) -> None:
        """Drop the connections (the controller restarted)."""
        self._client.close()
        self._urgent.close()

    def check_available(self) -> None:
        """Raise ControllerUnavailable, saying why, unless the controller is up."""
        sup = self.supervisor
        if sup is None:
            raise ControllerUnavailable(
                "this server runs without a controller (phrilab serve --no-controller)"
            )
        if not sup.available:
            why = f": {sup.last_error}" if sup.last_error else ""
            raise ControllerUnavailable(f"the controller is {sup.state.value}{why}")

    def request(self, type_: str, **fields: Any) -> dict[str, Any]:
        self.check_available()
        client = self._urgent if type_ == "estop" else self._client
        for attempt in (1, 2):
            try:
                return client.request(type_, **fields)
            except CommandError as exc:
                raise ControllerRefused(str(exc)) from None
            except ChannelUnavailable as exc:
                client.close()
                if attempt == 2 or type_ not in self.RETRY:
                    raise ControllerUnavailable(str(exc)) from None
        raise AssertionError("unreachable")
