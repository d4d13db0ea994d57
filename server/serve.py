"""Serving a station over HTTP until SIGINT/SIGTERM: what `phrilab serve` calls.

from server.serve import serve
serve(get_settings(), ServerOptions(), announce=print)
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import signal
import socket
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import uvicorn
from pydantic import SecretStr
from sqlalchemy.exc import OperationalError

from controller.errors import InputError
from server.app import create_app
from server.db import normalise_url
from server.migrate import upgrade
from server.settings import Settings
from server.station import ServerOptions, Station

GIL_SWITCH_S = 0.001
"""Python thread switch interval of the server process, s: the recorder's reader and the event
loop wait at most this long for the GIL when another thread (a request, the writer compressing
chunks) holds it, which bounds the prompt's latency (Python's default is 5 ms)."""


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
    lsl: str | None = None
    """The LSL streams, or why they are not running; None when not asked for."""


def _lsl_line(station: Station) -> str:
    if station.lsl is None:
        return f"not running: {station.lsl_error or 'no controller'}"
    data, events = station.lsl.stats()["source_ids"]
    return f"phrilab, phrilab-events (source ids {data}, {events})"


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


TOKEN_IN_URL = re.compile(r"(token=)[^&\s\"']+")


class RedactToken(logging.Filter):
    """Takes the operator token out of a log record (uvicorn logs `/ws/operator?token=...`)."""

    def __init__(self, token: str) -> None:
        super().__init__()
        self.token = token

    def redact(self, text: str) -> str:
        return TOKEN_IN_URL.sub(r"\1[redacted]", text.replace(self.token, "[redacted]"))

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = self.redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        return True


def private_files(settings: Settings) -> None:
    """The data directory 0700 and an SQLite database's files 0600, whatever made them."""
    data_dir = Path(settings.data_dir)
    data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(data_dir, 0o700)
    url = normalise_url(settings.database_url)
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        database = Path(url.database)
        if not database.exists():  # made 0600 now, so never readable by others meanwhile
            database.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            os.close(os.open(database, os.O_WRONLY | os.O_CREAT, 0o600))
        for path in (database, Path(f"{database}-wal"), Path(f"{database}-shm")):
            if path.exists():
                os.chmod(path, 0o600)


def serve(
    settings: Settings,
    options: ServerOptions | None = None,
    *,
    announce: Callable[[ServeInfo], None] = lambda info: None,
    log_level: str = "warning",
) -> int:
    """Migrate the database, start the station and serve HTTP until SIGINT/SIGTERM; then the
    controller is stopped first, the recorder flushed, and 0 returned."""
    options = options or ServerOptions()
    if not port_free(settings.host, settings.port):
        raise InputError(
            f"port {settings.port} on {settings.host} is in use (another phrilab serve?): "
            "choose another with --port"
        )
    private_files(settings)
    shown_db = normalise_url(settings.database_url).render_as_string(hide_password=True)
    try:
        revision = upgrade(settings.database_url)
    except OperationalError as exc:
        first = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise InputError(f"cannot open the database {shown_db}: {first}") from None
    if settings.operator_token is None:
        settings = settings.model_copy(
            update={"operator_token": SecretStr(secrets.token_urlsafe(24))}
        )
    app = create_app(settings, options)
    station: Station = app.state.station
    redact = RedactToken(station.operator_token)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "phrilab"):
        logging.getLogger(name).addFilter(redact)
    shown = socket.gethostname() if settings.host in ("0.0.0.0", "::") else settings.host
    base = f"http://{f'[{shown}]' if ':' in shown else shown}:{settings.port}"

    def started(st: Station) -> None:
        sup = st.supervisor
        if sup is None:
            what = "not managed (--no-controller)"
        else:
            cfg = sup.launch.config
            scale = f", time scale {cfg.time_scale:g}" if cfg.time_scale != 1.0 else ""
            what = f"{cfg.robot} robot at {cfg.rate_hz:g} Hz{scale}: {sup.state.value}" + (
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
                station=settings.station,
                liveview_url=f"{base}/live/?token={station.operator_token}"
                if station.liveview is not None
                else None,
                lsl=_lsl_line(station) if settings.lsl else None,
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
