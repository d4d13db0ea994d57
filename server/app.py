"""The FastAPI app of a station, made by a factory (nothing is built at import).

    from server.app import ServerOptions, create_app
    from server.settings import get_settings
    app = create_app(get_settings(data_dir="data"), ServerOptions(time_scale=4))
    # uvicorn.run(app) -- `phrilab serve` does this, after migrating the database

The app owns a `Station` (app.state.station): the database engine, the supervised controller
process, the recorder, the experiment manager and the WebSocket hubs. The lifespan starts
them (controller last) and stops them in the safe order: controller first (its `shutdown`
command brings the robot to a stop and finishes the running trial), then the recorder
(last read, everything written), then the database.

HTTP API under /api (OpenAPI at /openapi.json, docs at /docs); every route but
GET /api/health needs `Authorization: Bearer TOKEN`. Pages: / (operator console), /prompt
(participant prompt), /ui/* (static files). WebSockets: /ws/prompt (no token, nothing
personal) and /ws/operator (token). Errors are JSON `{"detail": "what is wrong"}`.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import logging
import math
import secrets
import socket
import sys
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import IntegrityError, OperationalError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from controller import __version__
from controller.errors import InputError, PhrilabError
from controller.wire import STOPPING_FLAGS, TrialPhase
from server.db import make_engine, make_sessionmaker, record_software_version
from server.manager import Conflict, ExperimentManager, NotFound
from server.migrate import require_head
from server.models import EventKind
from server.prompts import BroadcastHub, ControllerState, PromptHub
from server.recorder import (
    FLUSH_S,
    POLL_S,
    RECOVERY_ATTACH_S,
    PhaseChange,
    Recorder,
    prefer_cpu,
)
from server.recorder import RecorderListener as _Listener
from server.settings import Settings
from server.supervisor import (
    ControllerLaunch,
    ControllerLink,
    ControllerRefused,
    ControllerUnavailable,
    Supervisor,
)

log = logging.getLogger("phrilab.server")

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
STATE_PERIOD_S = 0.1
"""The operator console's state stream: one snapshot this often, s."""
GIL_SWITCH_S = 0.001
"""Python thread switch interval of the server process, s (see serve)."""


@dataclass(frozen=True)
class ServerOptions:
    """What `phrilab serve` adds to Settings: the controller process and the recorder."""

    controller: bool = True
    """Start and supervise a controller process (False: API only, e.g. unit tests)."""
    time_scale: float = 1.0
    sim_participant: str = "population"
    sim_material: str = "plywood"
    sim_seed: int = 1
    realtime: bool = True
    station: str = field(default_factory=socket.gethostname)
    """This station's name (sessions record where they ran)."""
    poll_s: float = POLL_S
    flush_s: float = FLUSH_S
    recovery_attach_s: float = RECOVERY_ATTACH_S
    ready_timeout_s: float = 20.0
    ui_dir: Path = UI_DIR
    liveview: bool = True
    """Run the viser live view on settings.viser_port (False: unit tests)."""


class Station(_Listener):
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
        time_scale = options.time_scale if settings.robot == "sim" else 1.0
        self.supervisor: Supervisor | None = None
        if options.controller:
            self.supervisor = Supervisor(
                ControllerLaunch(
                    data_dir=self.data_dir,
                    robot=settings.robot,
                    sensors=settings.sensors,
                    rate_hz=settings.rate_hz,
                    time_scale=time_scale,
                    sim_participant=options.sim_participant,
                    sim_material=options.sim_material,
                    sim_seed=options.sim_seed,
                    realtime=options.realtime,
                ),
                on_start=self._controller_started,
                on_exit=self._controller_exited,
                ready_timeout_s=options.ready_timeout_s,
            )
        self.link = ControllerLink(self.data_dir, self.supervisor)
        self.recorder = Recorder(
            self.sessions,
            self.data_dir,
            time_scale=time_scale,
            listener=self,
            poll_s=options.poll_s,
            flush_s=options.flush_s,
            recovery_attach_s=options.recovery_attach_s,
            active_session=lambda: self.manager.active_session_id(),
            realtime=options.realtime and options.controller,
            station=options.station,
        )
        self.manager = ExperimentManager(
            self.sessions,
            link=self.link,
            recorder=self.recorder,
            prompts=self.prompts,
            station=options.station,
            notify=self.operator_hub.publish,
            simulated_default=settings.robot == "sim",
            data_dir=self.data_dir,
        )
        self._state_task: asyncio.Task[None] | None = None
        self.on_started: list[Callable[[Station], None]] = []
        """Called (in a worker thread) once the station runs: `phrilab serve` prints then."""
        self._stop_thread: threading.Thread | None = None
        self._stop_lock = threading.Lock()
        self._stopped = False
        self.started_at: datetime | None = None
        self.loop_priority = "normal"
        self.liveview: Any = None  # server.liveview.LiveView once started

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
        self.manager.software_version_id = self.software_version_id
        self.manager.restore()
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
        for callback in self.on_started:
            callback(self)

    def _start_liveview(self) -> None:
        from server.liveview import LiveView  # viser only when serving

        view = LiveView(self.data_dir, host=self.settings.host, port=self.settings.viser_port)
        try:
            view.start()
        except (PhrilabError, OSError) as exc:  # the station runs on without it
            log.warning("live view not started: %s", exc)
            return
        self.liveview = view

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
            self.recorder.stop()
            self.engine.dispose()
            self._stopped = True
            log.info("station stopped")

    # ------------------------------------------------------------------ state for the console

    def controller_state(self) -> dict[str, Any]:
        sup = self.supervisor
        return {
            "supervisor": sup.info() if sup is not None else {"state": "disabled"},
            "reachable": self.recorder.attached and self.recorder.live()["writer_alive"],
            "status": json_safe(self.recorder.controller_status()),
            "live": self.recorder.live(),
            "recorder": self.recorder.stats(),
            "prompt": {**self.prompts.stats(), "loop_priority": self.loop_priority},
        }

    def snapshot(self) -> dict[str, Any]:
        state = self.controller_state()
        return {
            "type": "state",
            "wall_time": datetime.now(UTC).isoformat(),
            "mono_ns": time.monotonic_ns(),
            "controller": {
                "supervisor": state["supervisor"],
                "reachable": state["reachable"],
                "status": state["status"],
            },
            "live": state["live"],
            "session": self.manager.summary["session"],
            "trial": self.manager.summary["trial"],
            "prompt": self.prompts.current,
            "recorder": state["recorder"],
            "liveview": {"url": self.liveview.url} if self.liveview is not None else None,
        }

    async def _state_loop(self) -> None:
        while True:
            await asyncio.sleep(STATE_PERIOD_S)
            if self.operator_hub.clients:
                try:
                    self.operator_hub.publish(self.snapshot())
                except Exception:  # the stream must go on
                    log.exception("operator state snapshot")

    # ------------------------------------------------------------------ callbacks

    def _controller_started(self, pid: int) -> None:
        self.link.reset()
        self.prompts.update(cause="controller", controller=ControllerState.UP)
        self.operator_hub.publish({"type": "controller", "state": "running", "pid": pid})

    def _controller_exited(self, reason: str) -> None:
        self.link.reset()
        self.recorder.controller_exited(reason)
        self.prompts.update(cause="controller", controller=ControllerState.DOWN)
        try:
            self.manager.note_controller_exit(reason)
        except Exception:  # the database may be what failed
            log.exception("noting the controller's exit")

    def on_phase(self, change: PhaseChange) -> None:
        self.prompts.update(
            cause="phase",
            event_mono_ns=change.event_mono_ns,
            detected_mono_ns=change.detected_mono_ns,
            phase=change.phase,
            label=change.label,
            depth_m=change.depth_m,
        )
        self.operator_hub.publish(
            {
                "type": "phase",
                "trial_id": change.trial_id,
                "phase": _phase_name(change.phase),
                "previous": change.previous,
                "seq": change.seq,
                "t_s": change.t_s,
                "text": change.text,
            }
        )

    def on_progress(self, live: dict[str, Any]) -> None:
        latched = int(live.get("safety_flags", 0)) & int(STOPPING_FLAGS)
        inputs = self.prompts.inputs
        in_material = live["phase_code"] == TrialPhase.CONTACT
        if not (in_material or latched != inputs.latched or live["label"] != inputs.label):
            return
        t_s = live.get("t_s")
        self.prompts.update(
            cause="progress",
            event_mono_ns=self.recorder.clock.mono_ns(t_s) if t_s is not None else None,
            detected_mono_ns=time.monotonic_ns(),
            depth_m=live.get("depth_m") or 0.0,
            label=live["label"],
            latched=latched,
        )

    def on_controller_event(self, event: dict[str, Any]) -> None:
        self.operator_hub.publish({"type": "event", "event": event})

    def on_stream(self, attached: bool) -> None:
        if self.supervisor is None:
            state = ControllerState.UP if attached else ControllerState.DOWN
            self.prompts.update(cause="controller", controller=state)

    def on_trial_update(self, trial_id: int, status: Any, reason: str) -> None:
        try:
            self.manager.on_trial_update(trial_id, status, reason)
        except Exception:  # the recorder's writer must go on
            log.exception("trial %d update", trial_id)

    def _store_prompt(self, message: dict[str, Any]) -> None:
        self.recorder.store_event(
            EventKind.PROMPT,
            message["screen"],
            session_id=self.manager.active_session_id(),
            details={k: message.get(k) for k in ("title", "detail", "cause", "id", "trial")},
        )

    def _mirror_prompt(self, message: dict[str, Any]) -> None:
        self.operator_hub.publish({"type": "prompt", "prompt": message})


def json_safe(value: Any) -> Any:
    """`value` with NaN and infinities as None (JSON has neither; the controller's status
    document may hold them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _phase_name(phase: int) -> str:
    try:
        return TrialPhase(phase).name.lower()
    except ValueError:
        return str(phase)


# ---------------------------------------------------------------------------- errors


def _format_error(err: dict[str, Any]) -> str:
    parts = [str(part) for part in err.get("loc", ())]
    where = ".".join(parts[1:] if parts[:1] == ["body"] else parts) or "body"
    if err.get("type") == "json_invalid":
        why = (err.get("ctx") or {}).get("error", "")
        return f"malformed JSON in the request body{f': {why}' if why else ''}"
    if err.get("type") == "missing" and where == "body":
        return "the request needs a JSON body"
    return f"{where}: {err.get('msg', 'invalid')}"


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    errors = list(exc.errors())
    detail = "; ".join(_format_error(e) for e in errors[:5]) or "invalid request"
    if len(errors) > 5:
        detail += f"; and {len(errors) - 5} more"
    safe = jsonable_encoder(
        [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in errors]
    )
    return JSONResponse({"detail": detail, "errors": safe}, status_code=422)


def _status_handler(status: int) -> Callable[[Request, Exception], Awaitable[Response]]:
    async def handler(request: Request, exc: Exception) -> Response:
        return JSONResponse({"detail": str(exc)}, status_code=status)

    return handler


async def _integrity_error(request: Request, exc: Exception) -> Response:
    orig = getattr(exc, "orig", exc)
    first = str(orig).strip().splitlines()[0] if str(orig).strip() else type(orig).__name__
    return JSONResponse(
        {"detail": f"the change conflicts with stored data: {first}"}, status_code=409
    )


async def _operational_error(request: Request, exc: Exception) -> Response:
    log.error("database error: %s", exc)
    return JSONResponse(
        {"detail": "the database is unavailable or busy; try again"}, status_code=503
    )


async def _internal_error(request: Request, exc: Exception) -> Response:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse(
        {"detail": f"internal error ({type(exc).__name__}): see the server log"},
        status_code=500,
    )


class BodyLimit:
    """Refuses request bodies over `max_bytes` with 413, whether announced (Content-Length)
    or streamed; the body is read up front and replayed to the app."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    announced = int(value)
                except ValueError:
                    await self._refuse(send, 400, "invalid Content-Length header")
                    return
                if announced > self.max_bytes:
                    await self._too_large(send)
                    return
        body = bytearray()
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            if len(body) > self.max_bytes:
                await self._too_large(send)
                return
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": bytes(body), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, send: Send) -> None:
        await self._refuse(
            send, 413, f"request body too large: the limit is {self.max_bytes} bytes"
        )

    async def _refuse(self, send: Send, status: int, detail: str) -> None:
        payload = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(payload)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": payload})


# ---------------------------------------------------------------------------- factory


_NO_CONSOLE = """<!doctype html><meta charset="utf-8"><title>phrilab</title>
<body style="font:18px system-ui;margin:3em;max-width:40em">
<h1>phrilab station</h1>
<p>The operator console's files (<code>ui/index.html</code>) are missing from this
installation: reinstall phrilab from its repository.</p>
<p><a href="/docs">API docs</a> (send <code>Authorization: Bearer TOKEN</code>) ·
<a href="/prompt">participant prompt</a></p></body>"""


OPTIONAL_ROUTERS = ("export", "labels", "models")
"""Route modules under server/routes/ with `router = APIRouter()`, all behind the token."""


def create_app(settings: Settings, options: ServerOptions | None = None) -> FastAPI:
    """The station's app. Nothing starts until its lifespan runs (uvicorn, TestClient)."""
    from server.deps import require_operator
    from server.routes import conditions, participants, protocols, sessions, trials, ws
    from server.routes import controller as controller_routes

    options = options or ServerOptions()
    station = Station(settings, options)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await station.startup()
        try:
            yield
        finally:
            await station.shutdown()

    app = FastAPI(
        title="phrilab",
        version=__version__,
        summary="Human-robot collaborative-drilling studies: the station's experiment server",
        lifespan=lifespan,
    )
    app.state.station = station
    app.state.operator_token = station.operator_token

    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(InputError, _status_handler(422))
    app.add_exception_handler(NotFound, _status_handler(404))
    app.add_exception_handler(Conflict, _status_handler(409))
    app.add_exception_handler(ControllerRefused, _status_handler(409))
    app.add_exception_handler(ControllerUnavailable, _status_handler(503))
    app.add_exception_handler(PhrilabError, _status_handler(400))
    app.add_exception_handler(IntegrityError, _integrity_error)
    app.add_exception_handler(OperationalError, _operational_error)
    app.add_exception_handler(Exception, _internal_error)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    operator = [Depends(require_operator)]
    app.include_router(controller_routes.public_router, prefix="/api")
    for module in (participants, protocols, sessions, trials, controller_routes, conditions):
        app.include_router(module.router, prefix="/api", dependencies=operator)
    for name in OPTIONAL_ROUTERS:  # built separately; each may not be there yet
        try:
            extra = importlib.import_module(f"server.routes.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"server.routes.{name}":
                raise
        else:
            app.include_router(extra.router, prefix="/api", dependencies=operator)
    app.include_router(ws.router)

    ui_dir = Path(options.ui_dir)
    no_cache = {"Cache-Control": "no-cache"}

    @app.get("/", include_in_schema=False)
    def console() -> Response:
        index = ui_dir / "index.html"
        if index.is_file():
            return FileResponse(index, headers=no_cache)
        return HTMLResponse(_NO_CONSOLE, headers=no_cache)

    @app.get("/prompt", include_in_schema=False)
    def prompt_page() -> Response:
        page = ui_dir / "prompt.html"
        if not page.is_file():
            return HTMLResponse("<h1>prompt page missing (ui/prompt.html)</h1>", status_code=500)
        return FileResponse(page, headers=no_cache)

    app.mount("/ui", StaticFiles(directory=ui_dir, check_dir=False), name="ui")
    return app


# ---------------------------------------------------------------------------- serve


@dataclass(frozen=True)
class ServeInfo:
    """What `phrilab serve` prints once the station runs."""

    console_url: str
    docs_url: str
    prompt_url: str
    token: str
    database: str
    revision: str | None
    controller: str
    station: str
    liveview_url: str | None = None


def port_free(host: str, port: int) -> bool:
    """Whether host:port can be bound now (checked before starting anything)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def serve(
    settings: Settings,
    options: ServerOptions | None = None,
    *,
    announce: Callable[[ServeInfo], None] = lambda info: None,
    log_level: str = "warning",
) -> int:
    """Migrate the database, start the station and serve HTTP until SIGINT/SIGTERM; then the
    controller is stopped first, the recorder flushed, and 0 returned."""
    import signal

    import uvicorn

    from server.db import normalise_url
    from server.migrate import upgrade

    options = options or ServerOptions()
    if not port_free(settings.host, settings.port):
        raise InputError(
            f"port {settings.port} on {settings.host} is in use (another phrilab serve?): "
            "choose another with --port"
        )
    shown_db = normalise_url(settings.database_url).render_as_string(hide_password=True)
    try:
        revision = upgrade(settings.database_url)
    except OperationalError as exc:
        first = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise InputError(f"cannot open the database {shown_db}: {first}") from None
    if settings.operator_token is None:
        from pydantic import SecretStr

        settings = settings.model_copy(
            update={"operator_token": SecretStr(secrets.token_urlsafe(24))}
        )
    app = create_app(settings, options)
    station: Station = app.state.station
    shown = socket.gethostname() if settings.host in ("0.0.0.0", "::") else settings.host
    base = f"http://{f'[{shown}]' if ':' in shown else shown}:{settings.port}"

    def started(st: Station) -> None:
        sup = st.supervisor
        if sup is None:
            what = "not managed (--no-controller)"
        else:
            launch = sup.launch
            scale = f", time scale {launch.time_scale:g}" if launch.robot == "sim" else ""
            what = f"{launch.robot} robot at {launch.rate_hz} Hz{scale}: {sup.state.value}" + (
                f" (pid {sup.pid})" if sup.pid else ""
            )
        announce(
            ServeInfo(
                console_url=f"{base}/?token={station.operator_token}",
                docs_url=f"{base}/docs",
                prompt_url=f"{base}/prompt",
                token=station.operator_token,
                database=shown_db,
                revision=revision,
                controller=what,
                station=options.station if options else "",
                liveview_url=station.liveview.url if station.liveview is not None else None,
            )
        )

    station.on_started.append(started)

    class _Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            station.begin_shutdown()  # the controller first, while HTTP winds down
            super().handle_exit(sig, frame)

    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=log_level,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=3,
    )
    server = _Server(config)
    # The recorder's reader and the event loop wait at most this long for the GIL when another
    # thread (a request, the writer compressing chunks) holds it: prompt latency (default 5 ms).
    sys.setswitchinterval(GIL_SWITCH_S)
    if threading.current_thread() is threading.main_thread():
        # uvicorn re-raises the signal that stopped it once it is done; make that a no-op so a
        # clean shutdown ends with exit code 0.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: None)
    try:
        server.run()
    finally:
        station.stop_blocking()  # already done by the lifespan, unless a second Ctrl-C forced it
    return 0 if server.started else 1
