"""/live/: the live view (viser) behind the operator token. viser listens on loopback only
(server.station); this proxies its page and its WebSocket, each checked first.

    GET /live/?token=TOKEN       the page; sets the `phrilab_live` cookie (HttpOnly, Strict)
    GET /live/{path}             viser's other HTTP files (cookie, token query or Bearer)
    WS  /live, /live/{path}      viser's WebSocket (its page opens /live): the cookie or
                                 `?token=`, and an Origin, if sent, of this server (close 4401
                                 / 4403 otherwise)

Without the token: 401 (HTTP) or close code 4401 (WebSocket), nothing of viser's sent.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any
from urllib.parse import urlsplit

import httpx
from fastapi import APIRouter, Request, Response, WebSocket
from starlette.websockets import WebSocketDisconnect

from server.deps import token_matches
from server.errors import NotFound

router = APIRouter(include_in_schema=False)

COOKIE = "phrilab_live"
"""The cookie the page sets so that its WebSocket and files carry the token."""
HOP_HEADERS = frozenset({"content-type", "cache-control", "etag", "last-modified"})
"""viser's response headers passed on."""


def _presented(
    query: dict[str, str], cookies: dict[str, str], authorization: str | None
) -> str | None:
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return query.get("token") or cookies.get(COOKIE)


def _viser(request_app: Any) -> tuple[str, int]:
    live = request_app.state.station.liveview
    if live is None or live.port_bound is None:
        raise NotFound("the live view is not running (phrilab serve --no-liveview?)")
    return "127.0.0.1", int(live.port_bound)


@router.get("/live/{path:path}")
async def live_http(path: str, request: Request) -> Response:
    token = _presented(
        dict(request.query_params), dict(request.cookies), request.headers.get("authorization")
    )
    if token is None or not token_matches(token, request.app.state.operator_token):
        return Response(
            '{"detail": "the live view needs the operator token: open /live/?token=TOKEN"}',
            status_code=401,
            media_type="application/json",
        )
    host, port = _viser(request.app)
    async with httpx.AsyncClient(timeout=10.0) as client:
        upstream = await client.get(f"http://{host}:{port}/{path}")
    headers = {k: v for k, v in upstream.headers.items() if k.lower() in HOP_HEADERS}
    response = Response(upstream.content, status_code=upstream.status_code, headers=headers)
    response.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/live")
    return response


def _origin_ok(websocket: WebSocket) -> bool:
    """No Origin (not a browser), or the host this server was reached at."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc == websocket.headers.get("host", "")


@router.websocket("/live")  # what viser's page opens: the page's path without its slash
@router.websocket("/live/{path:path}")
async def live_ws(websocket: WebSocket, path: str = "") -> None:
    token = _presented(dict(websocket.query_params), dict(websocket.cookies), None)
    offered = [
        p.strip()
        for p in websocket.headers.get("sec-websocket-protocol", "").split(",")
        if p.strip()
    ]
    if token is None or not token_matches(token, websocket.app.state.operator_token):
        await websocket.close(code=4401, reason="operator token required")
        return
    if not _origin_ok(websocket):
        await websocket.close(code=4403, reason="cross-origin live view refused")
        return
    try:
        host, port = _viser(websocket.app)
    except NotFound:
        await websocket.close(code=1011, reason="the live view is not running")
        return
    from websockets.asyncio.client import connect

    async with connect(
        f"ws://{host}:{port}/{path}",
        subprotocols=offered or None,  # type: ignore[arg-type]
        max_size=None,
        compression=None,
    ) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)

        async def down() -> None:
            async for message in upstream:
                if isinstance(message, bytes):
                    await websocket.send_bytes(message)
                else:
                    await websocket.send_text(message)

        async def up() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                await upstream.send(data if data is not None else message.get("text", ""))

        tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
        with contextlib.suppress(WebSocketDisconnect):
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in tasks:
            task.cancel()
    with contextlib.suppress(RuntimeError):
        await websocket.close()
