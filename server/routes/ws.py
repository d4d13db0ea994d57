"""WebSockets: the participant's prompt page and the operator console's live state.

    /ws/prompt                  no token; nothing personal in it
    /ws/operator?token=TOKEN    or a first {"type": "auth", "token"} within 5 s

Every message is a model in server.messages (direction and units there). A socket sends the
current message first (the prompt, or Hello with a State), then every change, and a Ping when
it was idle for PING_S; a Ping from the browser is answered with a Pong. A bad or missing
operator token: an ErrorMessage, then close code 4401.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from controller import __version__
from server.deps import token_matches
from server.messages import (
    CLOSE_UNAUTHORIZED,
    Ack,
    Auth,
    ClientMessage,
    ErrorMessage,
    Hello,
    Ping,
    PingRequest,
    Pong,
    ServerMessage,
    from_console,
    from_prompt_page,
    to_json,
)
from server.prompts import BroadcastHub, Subscription

router = APIRouter()

PING_S = 2.0
"""An idle connection gets a ping this often, s (the page reconnects after 3 silent periods)."""
AUTH_TIMEOUT_S = 5.0


async def _send_loop(websocket: WebSocket, sub: Subscription) -> None:
    while True:
        text = await sub.get(timeout_s=PING_S)
        if text is None:
            text = to_json(Ping(mono_ns=time.monotonic_ns()))
        await websocket.send_text(text)


async def _serve(
    websocket: WebSocket,
    hub: BroadcastHub,
    first: ServerMessage,
    parse: Callable[[str], ClientMessage | None],
    on_message: Callable[[ClientMessage], ServerMessage | None],
) -> None:
    sub = hub.subscribe(first=first)
    sender = asyncio.create_task(_send_loop(websocket, sub))
    try:
        while True:
            message = parse(await websocket.receive_text())
            if message is not None:
                reply = on_message(message)
                if reply is not None:
                    sub.put(to_json(reply))
    except WebSocketDisconnect:
        pass
    finally:
        hub.unsubscribe(sub)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender


def _pong() -> Pong:
    return Pong(mono_ns=time.monotonic_ns())


@router.websocket("/ws/prompt")
async def prompt_socket(websocket: WebSocket) -> None:
    station = websocket.app.state.station
    await websocket.accept()

    def on_message(message: ClientMessage) -> ServerMessage | None:
        if isinstance(message, Ack):
            station.prompts.acknowledged(message.id, time.monotonic_ns())
        elif isinstance(message, PingRequest):
            return _pong()
        return None

    await _serve(
        websocket, station.prompts.hub, station.prompts.current, from_prompt_page, on_message
    )


@router.websocket("/ws/operator")
async def operator_socket(websocket: WebSocket, token: str | None = None) -> None:
    station = websocket.app.state.station
    await websocket.accept()
    if token is None:
        try:
            first = from_console(
                await asyncio.wait_for(websocket.receive_text(), timeout=AUTH_TIMEOUT_S)
            )
        except (TimeoutError, WebSocketDisconnect):
            first = None
        if isinstance(first, Auth):
            token = first.token
    if not token_matches(token, station.operator_token):
        detail = "operator token required" if token is None else "invalid operator token"
        with contextlib.suppress(Exception):
            await websocket.send_text(to_json(ErrorMessage(detail=detail)))
            await websocket.close(code=CLOSE_UNAUTHORIZED, reason=detail)
        return

    def on_message(message: ClientMessage) -> ServerMessage | None:
        return _pong() if isinstance(message, PingRequest) else None

    hello = Hello(version=__version__, state=station.snapshot())
    await _serve(websocket, station.operator_hub, hello, from_console, on_message)
