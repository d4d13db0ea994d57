"""The station: everything one running server owns, built in one place (the composition
root), started and stopped in the safe order.

    station = Station(get_settings(data_dir="data", time_scale=4), ServerOptions())
    await station.startup()      # what the app's lifespan does
    ...
    await station.shutdown()

It owns the database engine, the supervised controller process and its command link, the
recorder (and its listener), the session and trial services, the controller commands, the
prompt page's and the console's WebSocket hubs, and the live view. `startup` starts them
(controller last); `shutdown` stops them in the safe order: controller first (its `shutdown`
command brings the robot to a stop and finishes the running trial), then the recorder (last
read, everything written), then the database.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from controller.config import config_to_dict
from controller.errors import PhrilabError
from server.console_feed import ConsoleFeed
from server.controller_commands import ControllerCommands
from server.db import make_engine, make_sessionmaker, record_software_version
from server.listener import StationListener
from server.liveview import LiveView
from server.lsl import LslOutlet, TrialContexts
from server.messages import (
    ControllerStarted,
    ControllerView,
    LiveViewLink,
    Prompt,
    PromptMirror,
    State,
    Storage,
    json_safe,
)
from server.migrate import require_head
from server.models import EventKind
from server.priority import prefer_cpu
from server.prompts import BroadcastHub, ControllerState, PromptHub
from server.recorder import FLUSH_S, POLL_S, RECOVERY_ATTACH_S, Recorder
from server.session_service import SessionService
from server.settings import Settings, controller_config
from server.supervisor import ControllerLaunch, ControllerLink, Supervisor, SupervisorState
from server.trial_service import TrialService

LIVEVIEW_HOST = "127.0.0.1"
"""viser's bind address: never reachable from the network without the server's token check."""
LIVEVIEW_PATH = "/live/"
"""The live view as browsers open it (server.routes.live, the operator token checked)."""

log = logging.getLogger("phrilab.server")

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
STATE_PERIOD_S = 0.1
"""The operator console's state stream: one snapshot this often, s."""
PROMPT_DETAILS = ("title", "detail", "cause", "id", "trial")
"""What the events table keeps of each prompt screen shown."""


@dataclass(frozen=True)
class ServerOptions:
    """How this server process runs, beyond the station's configuration (server.settings):
    the controller process on or off, the recorder's timings, the UI, the live view."""

    controller: bool = True
    """Start and supervise a controller process (False: API only, e.g. unit tests)."""
    poll_s: float = POLL_S
    flush_s: float = FLUSH_S
    recovery_attach_s: float = RECOVERY_ATTACH_S
    ready_timeout_s: float = 20.0
    ui_dir: Path = UI_DIR
    liveview: bool = True
    """Run the viser live view on settings.viser_port (False: unit tests)."""


class Station:
    """Everything one running server owns. Built by create_app, started by its lifespan."""

    def __init__(self, settings: Settings, options: ServerOptions) -> None:
        self.settings = settings
        self.options = options
        token = settings.operator_token
        self.operator_token = (
            token.get_secret_value() if token is not None else secrets.token_urlsafe(24)
        )
        self.data_dir = Path(settings.data_dir).resolve()
        self.engine = make_engine(settings.database_url)
        self.sessions = make_sessionmaker(self.engine)
        self.software_version_id: int | None = None
        self.operator_hub = BroadcastHub(max_queue=2000)
        self.prompts = PromptHub(BroadcastHub(latest_only=True), on_screen=self._store_prompt)
        self.prompts.mirrors.append(self._mirror_prompt)
        self.supervisor: Supervisor | None = None
        if options.controller:
            self.supervisor = Supervisor(
                ControllerLaunch(controller_config(settings)),
                on_start=self._controller_started,
                on_exit=self._controller_exited,
                ready_timeout_s=options.ready_timeout_s,
            )
        self.link = ControllerLink(self.data_dir, self.supervisor)
        lock = threading.RLock()  # one state change of a session or trial at a time
        self.feed = ConsoleFeed(self.sessions, settings.station, notify=self.operator_hub.publish)
        self.session_service = SessionService(
            self.sessions,
            station=settings.station,
            lock=lock,
            prompts=self.prompts,
            feed=self.feed,
            simulated_default=settings.robot == "sim",
        )
        self.listener = StationListener(
            self.prompts,
            self.operator_hub,
            on_trial_update=lambda *update: self.trial_service.on_trial_update(*update),
            mono_ns=lambda t_s: self.recorder.clock.mono_ns(t_s),
            supervised=self.supervisor is not None,
        )
        self.recorder = Recorder(
            self.sessions,
            self.data_dir,
            time_scale=settings.time_scale,
            listener=self.listener,
            poll_s=options.poll_s,
            flush_s=options.flush_s,
            recovery_attach_s=options.recovery_attach_s,
            active_session=self.session_service.active_session_id,
            realtime=settings.realtime and options.controller,
            station=settings.station,
        )
        self.trial_service = TrialService(
            self.sessions,
            station=settings.station,
            lock=lock,
            link=self.link,
            recorder=self.recorder,
            prompts=self.prompts,
            feed=self.feed,
            session_service=self.session_service,
            data_dir=self.data_dir,
            limits=settings.safety,
            # A UDP peer may be the simulation (it says so per packet): the controller decides.
            simulated=settings.robot == "sim" or settings.robot.startswith("udp://"),
        )
        self.commands = ControllerCommands(
            self.sessions,
            self.link,
            active_session=self.session_service.active_session_id,
            notify=self.operator_hub.publish,
        )
        self._state_task: asyncio.Task[None] | None = None
        self.on_started: list[Callable[[Station], None]] = []
        """Called (in a worker thread) once the station runs: `phrilab serve` prints then."""
        self._stop_thread: threading.Thread | None = None
        self._stop_lock = threading.Lock()
        self._stopped = False
        self.started_at: datetime | None = None
        self.loop_priority = "normal"
        self.liveview: LiveView | None = None
        self.lsl: LslOutlet | None = None
        self.lsl_error = ""
        """Why the LSL outlets asked for (settings.lsl) are not running, "" when they are."""

    # ------------------------------------------------------------------ lifecycle

    async def startup(self) -> None:
        if self.recorder.realtime:  # the event loop sends the prompt: same treatment as the reader
            self.loop_priority = prefer_cpu()
        loop = asyncio.get_running_loop()
        self.operator_hub.bind(loop)
        self.prompts.hub.bind(loop)
        await asyncio.to_thread(self._start_blocking)
        self._state_task = asyncio.create_task(self._state_loop(), name="operator-state")
        self.started_at = datetime.now(UTC)

    def _start_blocking(self) -> None:
        require_head(self.engine)
        self.software_version_id = record_software_version(self.engine)
        self.session_service.software_version_id = self.software_version_id
        self.trial_service.software_version_id = self.software_version_id
        self.session_service.restore()
        self.recorder.start()
        if self.supervisor is not None:
            self.prompts.update(cause="controller", controller=ControllerState.STARTING)
            self.supervisor.start()
            if not self.supervisor.wait_ready(self.options.ready_timeout_s):
                log.warning(
                    "the controller is not up yet (%s); the server runs on and keeps trying",
                    self.supervisor.last_error or self.supervisor.state.value,
                )
        else:
            self.prompts.update(cause="controller", controller=ControllerState.UP)
        if self.options.liveview and self.options.controller:
            self._start_liveview()
        if self.settings.lsl and self.options.controller:
            self._start_lsl()
        for callback in self.on_started:
            callback(self)

    def _start_liveview(self) -> None:
        # loopback only, whatever --host: browsers reach it through /live/ with the token
        view = LiveView(self.data_dir, host=LIVEVIEW_HOST, port=self.settings.viser_port)
        try:
            view.start()
        except (PhrilabError, OSError) as exc:  # the station runs on without it
            log.warning("live view not started: %s", exc)
            return
        self.liveview = view

    def _start_lsl(self) -> None:
        s = self.settings
        outlet = LslOutlet(
            self.data_dir,
            station=s.station,
            rate_hz=s.rate_hz,
            time_scale=s.time_scale,
            contexts=TrialContexts(self.sessions),
        )
        try:
            outlet.start()
        except (ImportError, RuntimeError, OSError) as exc:  # the station runs on without it
            self.lsl_error = str(exc) or repr(exc)
            log.warning("LSL outlets not started: %s", self.lsl_error)
            return
        self.lsl = outlet

    def begin_shutdown(self) -> None:
        """Start stopping the controller now (a signal arrived), without waiting for it."""
        if self.supervisor is not None and self._stop_thread is None:
            self._stop_thread = threading.Thread(
                target=self.supervisor.stop, name="controller-stop", daemon=True
            )
            self._stop_thread.start()

    async def shutdown(self) -> None:
        if self._state_task is not None:
            self._state_task.cancel()
        await asyncio.to_thread(self.stop_blocking)
        self.operator_hub.bind(None)
        self.prompts.hub.bind(None)

    def stop_blocking(self) -> None:
        """Controller, recorder, database, in that order (idempotent; blocks)."""
        with self._stop_lock:
            if self._stopped:
                return
            if self.supervisor is not None:
                self.supervisor.stop()  # first: the robot to a safe stop, the trial finished
            if self.liveview is not None:
                self.liveview.stop()
            if self.lsl is not None:
                self.lsl.stop()  # after the controller: its last markers go out
            self.recorder.stop()
            self.engine.dispose()
            self._stopped = True
            log.info("station stopped")

    # ------------------------------------------------------------------ state for the console

    def controller_state(self) -> dict[str, Any]:
        """What GET /api/controller shows (ControllerPublic's fields)."""
        sup = self.supervisor
        disabled = {"state": SupervisorState.DISABLED.value}
        return {
            "supervisor": sup.info() if sup is not None else disabled,
            "config": config_to_dict(sup.launch.config) if sup is not None else None,
            "reachable": self.recorder.attached and self.recorder.live()["writer_alive"],
            "status": json_safe(self.recorder.controller_status()),
            "live": self.recorder.live(),
            "recorder": self.recorder.stats(),
            "prompt": {**self.prompts.stats(), "loop_priority": self.loop_priority},
            "lsl": self.lsl.stats() if self.lsl is not None else None,
        }

    def snapshot(self) -> State:
        """The console's State now."""
        state = self.controller_state()
        return State(
            wall_time=datetime.now(UTC).isoformat(),
            mono_ns=time.monotonic_ns(),
            controller=ControllerView(
                supervisor=state["supervisor"],
                reachable=state["reachable"],
                status=state["status"],
            ),
            live=state["live"],
            session=self.feed.summary["session"],
            trial=self.feed.summary["trial"],
            prompt=self.prompts.current,
            prompt_clients=self.prompts.hub.clients,
            recorder=state["recorder"],
            liveview=LiveViewLink(url=LIVEVIEW_PATH) if self.liveview is not None else None,
            storage=Storage.model_validate(state["recorder"]["storage"]),
        )

    async def _state_loop(self) -> None:
        while True:
            await asyncio.sleep(STATE_PERIOD_S)
            if self.operator_hub.clients:
                try:
                    self.operator_hub.publish(self.snapshot())
                except Exception:  # the stream must go on
                    log.exception("operator state snapshot")

    # ------------------------------------------------------------------ wiring

    def _controller_started(self, pid: int) -> None:
        self.link.reset()
        self.prompts.update(cause="controller", controller=ControllerState.UP)
        self.operator_hub.publish(ControllerStarted(pid=pid))

    def _controller_exited(self, reason: str) -> None:
        self.link.reset()
        self.recorder.controller_exited(reason)
        self.prompts.update(cause="controller", controller=ControllerState.DOWN)
        try:
            self.commands.controller_exited(reason)
        except Exception:  # the database may be what failed
            log.exception("noting the controller's exit")

    def _store_prompt(self, message: Prompt) -> None:
        shown = message.model_dump(mode="json")
        self.recorder.store_event(
            EventKind.PROMPT,
            message.screen,
            session_id=self.session_service.active_session_id(),
            details={k: shown.get(k) for k in PROMPT_DETAILS},
        )

    def _mirror_prompt(self, message: Prompt) -> None:
        self.operator_hub.publish(PromptMirror(prompt=message))
