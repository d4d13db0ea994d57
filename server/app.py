"""The FastAPI app of a station, made by a factory (nothing is built at import).

    from server.app import create_app
    from server.settings import get_settings
    from server.station import ServerOptions
    app = create_app(get_settings(data_dir="data", time_scale=4), ServerOptions())
    # uvicorn.run(app) -- `phrilab serve` does this (server.serve), after migrating the database

The app owns a `server.station.Station` (app.state.station); its lifespan starts the station
and stops it in the safe order. The protocols' Results (server.results, app.state.results)
read the station's database.

HTTP API under /api (OpenAPI at /openapi.json, docs at /docs); every route but
GET /api/health needs `Authorization: Bearer TOKEN`. Pages: / (operator console), /prompt
(participant prompt), /ui/* (static files). WebSockets: /ws/prompt (no token, nothing
personal) and /ws/operator (token), their messages in server.messages. Errors are JSON
`{"detail": "what is wrong"}` (server.errors).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.staticfiles import StaticFiles

from controller import __version__
from server.deps import require_operator
from server.errors import add_error_handlers
from server.middleware import BodyLimit
from server.results import StudyResults
from server.routes import (
    conditions,
    export,
    labels,
    models,
    pages,
    participants,
    protocols,
    results,
    sessions,
    trials,
    ws,
)
from server.routes import controller as controller_routes
from server.settings import Settings
from server.station import ServerOptions, Station

API_ROUTERS = (
    participants,
    protocols,
    sessions,
    trials,
    controller_routes,
    conditions,
    export,
    labels,
    models,
    results,
)
"""Route modules mounted under /api behind the operator token, each with `router`."""


def create_app(settings: Settings, options: ServerOptions | None = None) -> FastAPI:
    """The station's app. Nothing starts until its lifespan runs (uvicorn, TestClient)."""
    station = Station(settings, options or ServerOptions())
    # The analysis never runs while this station records a trial (GIL, CPU: server.results).
    study_results = StudyResults(
        station.sessions, busy=lambda: station.feed.summary["trial"] is not None
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await station.startup()
        try:
            yield
        finally:
            study_results.close()
            await station.shutdown()

    app = FastAPI(
        title="phrilab",
        version=__version__,
        summary="Human-robot collaborative-drilling studies: the station's experiment server",
        lifespan=lifespan,
    )
    app.state.station = station
    app.state.operator_token = station.operator_token
    app.state.ui_dir = Path(station.options.ui_dir)
    app.state.results = study_results
    add_error_handlers(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    operator = [Depends(require_operator)]
    app.include_router(controller_routes.public_router, prefix="/api")
    for module in API_ROUTERS:
        app.include_router(module.router, prefix="/api", dependencies=operator)
    app.include_router(ws.router)
    app.include_router(pages.router)
    app.mount("/ui", StaticFiles(directory=app.state.ui_dir, check_dir=False), name="ui")
    return app
