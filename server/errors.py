"""The API's errors: what a request can fail with, and how each becomes a JSON response.

Every error response is `{"detail": "what is wrong"}` (validation errors add `errors`, the
offending fields). The statuses:

    NotFound, an unknown id                   404
    Conflict, the action does not fit now     409   (also ControllerRefused, IntegrityError)
    InputError, bad input naming the field    422   (also request validation, a body that is
                                                     not UTF-8 JSON or nests too deep, a
                                                     number or date the database cannot hold)
    ControllerUnavailable                     503   (also OperationalError: the database, and
                                                     a data directory that cannot be written)
    no space left on the data directory       507
    another PhrilabError                      400
    anything else                             500   (logged with its traceback)

`Message` (server.schemas) is the body of every one of them; `ERROR_RESPONSES` declares them
in the OpenAPI (server.app adds each route's).

    add_error_handlers(app)   # what create_app does
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DataError, IntegrityError, OperationalError, StatementError
from starlette.exceptions import HTTPException
from starlette.routing import Match

from controller.errors import InputError, PhrilabError
from server.schemas import Message
from server.supervisor import ControllerRefused, ControllerUnavailable

log = logging.getLogger("phrilab.server")

SHOWN_ERRORS = 5
"""Validation errors spelled out in `detail`; the rest are counted."""


class NotFound(PhrilabError):
    """An id that does not exist (404)."""


class Conflict(PhrilabError):
    """The action does not fit the current state (409)."""


class TooLarge(PhrilabError):
    """A request body (an upload) over its size limit (413)."""


NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT})
"""OS errors of a full disk: 507."""
NOT_WRITABLE = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})
"""OS errors of a data directory that cannot be written: 503."""
BODY_UNPARSED = "There was an error parsing the body"
"""FastAPI's 400 for a JSON body it could not decode (not UTF-8, nested too deep)."""


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": Message, "description": what}
    for status, what in (
        (400, "another refusal"),
        (401, "no or a wrong operator token"),
        (404, "an unknown id"),
        (409, "the action does not fit the station's state now"),
        (413, "the request body is over its limit"),
        (422, "bad input: `detail` names the field, `errors` lists each"),
        (503, "the controller or the database is unavailable"),
        (507, "the station's disk is full"),
    )
}
"""Every error an operator route can answer, with its body, for the OpenAPI (server.app)."""


def add_error_handlers(app: FastAPI) -> None:
    """Map each error type onto its status (the most specific handler wins)."""
    app.add_exception_handler(HTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(InputError, _status_handler(422))
    app.add_exception_handler(NotFound, _status_handler(404))
    app.add_exception_handler(Conflict, _status_handler(409))
    app.add_exception_handler(TooLarge, _status_handler(413))
    app.add_exception_handler(ControllerRefused, _status_handler(409))
    app.add_exception_handler(ControllerUnavailable, _status_handler(503))
    app.add_exception_handler(PhrilabError, _status_handler(400))
    app.add_exception_handler(IntegrityError, _integrity_error)
    app.add_exception_handler(OperationalError, _operational_error)
    app.add_exception_handler(DataError, _out_of_range)
    app.add_exception_handler(StatementError, _statement_error)
    app.add_exception_handler(OverflowError, _out_of_range)
    app.add_exception_handler(RecursionError, _too_deep)
    app.add_exception_handler(OSError, _os_error)
    app.add_exception_handler(Exception, _internal_error)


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
    shown = errors[:SHOWN_ERRORS]
    detail = "; ".join(_format_error(e) for e in shown) or "invalid request"
    if len(errors) > SHOWN_ERRORS:
        detail += f"; and {len(errors) - SHOWN_ERRORS} more"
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


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    if exc.status_code == 400 and exc.detail == BODY_UNPARSED:  # documented as 422
        cause = exc.__cause__
        why = (
            "nested too deep"
            if isinstance(cause, RecursionError)
            else "not UTF-8"
            if isinstance(cause, UnicodeDecodeError)
            else type(cause).__name__
            if cause is not None
            else "unreadable"
        )
        return JSONResponse({"detail": f"malformed JSON in the request body: {why}"}, 422)
    headers = getattr(exc, "headers", None)
    if exc.status_code == 405:  # the methods of every route on this path, not the first's
        headers = {**(headers or {}), "Allow": ", ".join(allowed_methods(request))}
    if exc.status_code in (204, 304):
        return Response(status_code=exc.status_code, headers=headers)
    return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """The methods some route of the app answers on the request's path."""
    methods: set[str] = set()
    for route in request.app.router.routes:
        match, _ = route.matches({**request.scope, "method": "GET"})
        if match == Match.NONE:
            match, _ = route.matches({**request.scope, "method": "POST"})
        route_methods = getattr(route, "methods", None)
        if match != Match.NONE and route_methods:
            methods |= set(route_methods)
    return sorted(methods)


async def _out_of_range(request: Request, exc: Exception) -> Response:
    log.info("out of range on %s %s: %s", request.method, request.url.path, exc)
    return JSONResponse(
        {"detail": "a number or a date in the request is out of the range the database holds"},
        status_code=422,
    )


async def _statement_error(request: Request, exc: Exception) -> Response:
    orig = getattr(exc, "orig", None)
    if isinstance(orig, OverflowError | ValueError):  # a parameter the driver cannot bind
        return await _out_of_range(request, exc)
    return await _internal_error(request, exc)


async def _too_deep(request: Request, exc: Exception) -> Response:
    return JSONResponse({"detail": "the request nests too deep to be read"}, status_code=422)


async def _os_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, OSError)
    if exc.errno in NO_SPACE:
        log.error("no space on %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(
            {"detail": f"the station's disk is full ({exc.strerror}): free space and retry"},
            status_code=507,
        )
    if exc.errno in NOT_WRITABLE:
        log.error("not writable on %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(
            {
                "detail": f"the station's data directory cannot be written ({exc.strerror}): "
                "storage is unavailable, retry once it is back"
            },
            status_code=503,
        )
    return await _internal_error(request, exc)


async def _internal_error(request: Request, exc: Exception) -> Response:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse(
        {"detail": f"internal error ({type(exc).__name__}): see the server log"},
        status_code=500,
    )
