"""`GET /api/export?format=sqlite|csv|parquet[&session=ID...]`: the trial database, streamed.

The router's path is `/export`; the app mounts it under `/api`.

    curl -H "Authorization: Bearer $TOKEN" -OJ "http://127.0.0.1:8000/api/export?format=parquet"

Operators only (bearer token). The export is built in a scratch folder first (so a bad
request or a database error still gets a proper status code), then streamed in 1 MiB
pieces: the SQLite file as is (`application/vnd.sqlite3`, with `Content-Length` and a
`Repr-Digest` SHA-256), CSV and Parquet folders as a zip written on the fly
(`application/zip`, members under `phrilab-export-<UTC stamp>-<format>/`, `manifest.json`
first). The scratch folder is deleted once the response ends.

This module is self-contained (its own token check and database session). The app factory
includes `router` with `prefix="/api"` and sets on `app.state`:

- `operator_token`: the operator's bearer token (`str` or pydantic `SecretStr`);
- `sessionmaker`: a `sqlalchemy.orm.sessionmaker` of the trial database, or else `station`
  with a `sessions` sessionmaker (what `server.app.Station` has);
- optionally `settings` (a `server.settings.Settings`) or `station.data_dir`: scratch
  exports go to `<data_dir>/exports` (without either, to the system's temporary folder).
"""

from __future__ import annotations

import base64
import hmac
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import StreamingResponse
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from controller.errors import InputError
from server.export import ExportFormat, stream_export
from server.schemas import Id

router = APIRouter()

SCRATCH_DIR = "exports"
"""Folder under `settings.data_dir` where exports are built before streaming."""


def _secret(value: Any) -> str | None:
    if value is None:
        return None
    get = getattr(value, "get_secret_value", None)
    return str(get() if callable(get) else value)


def require_operator(request: Request) -> None:
    """401 unless the request carries `Authorization: Bearer <app.state.operator_token>`."""
    expected = _secret(getattr(request.app.state, "operator_token", None))
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    ok = (
        expected is not None
        and scheme.lower() == "bearer"
        and hmac.compare_digest(given.strip().encode(), expected.encode())
    )
    if not ok:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="operator token required",
            headers={"WWW-Authenticate": "Bearer"},
        )


def db_session(request: Request) -> Iterator[Session]:
    """A session from `app.state.sessionmaker` (else `app.state.station.sessions`), closed
    after the request."""
    state = request.app.state
    maker = getattr(state, "sessionmaker", None)
    if maker is None:
        maker = state.station.sessions
    with maker() as session:
        yield session


OperatorDep = Annotated[None, Depends(require_operator)]
SessionDep = Annotated[Session, Depends(db_session)]


def _scratch_dir(request: Request) -> Path | None:
    state = request.app.state
    data_dir = getattr(getattr(state, "settings", None), "data_dir", None)
    if data_dir is None:
        data_dir = getattr(getattr(state, "station", None), "data_dir", None)
    return None if data_dir is None else Path(data_dir) / SCRATCH_DIR


@router.get(
    "/export",
    summary="Export the trial database (SQLite file, or a zip of CSV or Parquet files)",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"application/vnd.sqlite3": {}, "application/zip": {}}},
        400: {"description": "bad request (e.g. unknown session)"},
        401: {"description": "operator token missing or wrong"},
    },
)
def export_data(
    request: Request,
    _operator: OperatorDep,
    db: SessionDep,
    fmt: Annotated[ExportFormat, Query(alias="format")],
    session_ids: Annotated[list[Id] | None, Query(alias="session")] = None,
) -> StreamingResponse:
    # A sync endpoint: FastAPI runs it in a worker thread, so building does not block the loop.
    try:
        stream = stream_export(db, fmt, session_ids=session_ids, work_dir=_scratch_dir(request))
    except InputError as exc:
        raise HTTPException(status.HTTP_400_BAD_REQUEST, detail=str(exc)) from None
    finally:
        db.close()  # ends the read snapshot now, not after the last byte is sent
    headers = {"Content-Disposition": f'attachment; filename="{stream.filename}"'}
    if stream.size is not None:
        headers["Content-Length"] = str(stream.size)
    if stream.sha256 is not None:
        digest = base64.b64encode(bytes.fromhex(stream.sha256)).decode()
        headers["Repr-Digest"] = f"sha-256=:{digest}:"
    return StreamingResponse(
        iter(stream),
        media_type=stream.media_type,
        headers=headers,
        background=BackgroundTask(stream.close),  # also if the client went away mid-stream
    )
