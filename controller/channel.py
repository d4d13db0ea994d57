"""The command channel: a local socket between the server (client) and the controller.

Newline-delimited JSON, every message typed in controller.wire.commands. A connection proves
it holds the data dir's key without sending it: the controller sends a random nonce, the
client answers with HMAC-SHA256(key, nonce). The key is generated per data dir
(`controller.key`, mode 0600).

    with ChannelClient(data_dir) as c:
        c.request("ping")
        c.request("arm", trial_id=7, condition={...}, target_depth_m=0.005)
        c.call(PingRequest(id=0))               # the typed result: PingResult

Failures are told apart by class, never by message: ChannelUnavailable (the controller
cannot be reached, the channel broke, or the handshake failed: ChannelSchemaMismatch,
ChannelKeyRefused) and CommandError (the controller answered no; one subclass per
ErrorCode: CommandInvalid, CommandRefused, CommandBusy, CommandInternal). Both are
ChannelErrors.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import selectors
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from controller.errors import InputError, PhrilabError
from controller.realtime import demote_current_thread
from controller.wire.commands import (
    CHANNEL_VERSION,
    MAX_MESSAGE_BYTES,
    RESULTS,
    AuthAnswer,
    AuthReply,
    Challenge,
    ChannelError,
    Command,
    CommandBusy,
    CommandError,
    CommandInternal,
    CommandInvalid,
    CommandRefused,
    ErrorCode,
    ErrorReply,
    OkReply,
    Reply,
    Request,
    command_error,
    decode_as,
    decode_command,
    encode,
)
from controller.wire.records import SCHEMA_VERSION

KEY_FILE = "controller.key"
SOCKET_FILE = "controller.sock"
R = TypeVar("R", bound=msgspec.Struct)


class ChannelUnavailable(ChannelError):
    """The controller cannot be reached: none listens, the channel broke, or its reply could
    not be read."""


class ChannelSchemaMismatch(ChannelUnavailable):
    """The controller speaks another schema version (record layout or channel messages)."""

    code = ErrorCode.SCHEMA


class ChannelKeyRefused(ChannelUnavailable):
    """The controller did not accept this side's proof of the channel key."""

    code = ErrorCode.UNAUTHORIZED


def key_for(data_dir: str | Path) -> bytes:
    """The data dir's channel key, created (0600) if missing."""
    path = Path(data_dir) / KEY_FILE
    try:
        return bytes.fromhex(path.read_text().strip())
    except FileNotFoundError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    key = secrets.token_bytes(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another process created it first
        return bytes.fromhex(path.read_text().strip())
    with os.fdopen(fd, "w") as f:
        f.write(key.hex())
    return key


def address_for(data_dir: str | Path) -> str:
    """Socket address: a file in the data dir, or an abstract name if the path is too long."""
    path = str(Path(data_dir).resolve() / SOCKET_FILE)
    if len(path.encode()) < 100:
        return path
    return "\0phrilab-" + hashlib.sha256(path.encode()).hexdigest()[:24]


def _mac(key: bytes, nonce: bytes) -> str:
    return hmac.new(key, nonce, hashlib.sha256).hexdigest()


Handler = Callable[[Command], msgspec.Struct]

_ANY: Any = msgspec.json.Decoder()
_AUTH: Any = msgspec.json.Decoder(AuthAnswer)
_CHALLENGE: Any = msgspec.json.Decoder(Challenge)
_AUTH_REPLY: Any = msgspec.json.Decoder(AuthReply)
_REPLY: Any = msgspec.json.Decoder(Reply)


def error_reply(rid: int | None, exc: BaseException) -> ErrorReply:
    """The error reply for what a request raised: a CommandError keeps its code; other
    InputErrors are invalid requests, other PhrilabErrors refusals, anything else a bug."""
    if isinstance(exc, CommandError):
        return ErrorReply(id=rid, error=str(exc), code=exc.code)
    if isinstance(exc, InputError):
        return ErrorReply(id=rid, error=str(exc), code=ErrorCode.INVALID)
    if isinstance(exc, PhrilabError):
        return ErrorReply(id=rid, error=str(exc), code=ErrorCode.REFUSED)
    return ErrorReply(id=rid, error=f"internal error: {exc!r}", code=ErrorCode.INTERNAL)


class ChannelServer:
    """Serves requests in a background thread; `handler` runs there and returns the result
    (or raises: a CommandError keeps its code in the reply, see `error_reply`)."""

    def __init__(self, data_dir: str | Path, handler: Handler) -> None:
        self.key = key_for(data_dir)
        self.address = address_for(data_dir)
        self._handler = handler
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connections = 0
        self.rejected = 0
        if not self.address.startswith("\0"):
            try:
                os.unlink(self.address)
            except FileNotFoundError:
                pass
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(self.address)
        if not self.address.startswith("\0"):
            os.chmod(self.address, 0o600)
        self._sock.listen(8)
        self._sock.setblocking(False)
        self._sel.register(self._sock, selectors.EVENT_READ, None)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._serve, name="command-channel", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving, close every connection and remove the socket; safe twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for key in list(self._sel.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]
        self._sel.close()
        if not self.address.startswith("\0"):
            try:
                os.unlink(self.address)
            except FileNotFoundError:
                pass

    @property
    def connected(self) -> int:
        """Authenticated connections open now."""
        return sum(1 for k in self._sel.get_map().values() if k.data and k.data["auth"])

    def _serve(self) -> None:
        demote_current_thread()
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.1):
                if key.data is None:
                    self._accept()
                else:
                    self._read(key)

    def _accept(self) -> None:
        try:
            conn, _ = self._sock.accept()
        except BlockingIOError:
            return
        conn.setblocking(False)
        nonce = secrets.token_bytes(16)
        state = {"nonce": nonce, "auth": False, "buf": b""}
        self._sel.register(conn, selectors.EVENT_READ, state)
        challenge = Challenge(nonce=nonce.hex(), version=SCHEMA_VERSION, channel=CHANNEL_VERSION)
        self._send(conn, challenge)

    def _send(self, conn: socket.socket, msg: msgspec.Struct) -> None:
        data = encode(msg)
        conn.setblocking(True)
        try:
            conn.sendall(data)
        except OSError:
            pass
        finally:
            conn.setblocking(False)

    def _drop(self, conn: socket.socket) -> None:
        self._sel.unregister(conn)
        conn.close()

    def _read(self, key: selectors.SelectorKey) -> None:
        conn: socket.socket = key.fileobj  # type: ignore[assignment]
        state = key.data
        try:
            chunk = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(conn)
            return
        state["buf"] += chunk
        if len(state["buf"]) > MAX_MESSAGE_BYTES and b"\n" not in state["buf"]:
            self._send(conn, error_reply(None, CommandInvalid("message too large")))
            self._drop(conn)
            return
        while b"\n" in state["buf"]:
            line, state["buf"] = state["buf"].split(b"\n", 1)
            if not self._line(conn, state, line):
                self._drop(conn)
                return

    def _line(self, conn: socket.socket, state: dict[str, Any], line: bytes) -> bool:
        if not state["auth"]:
            return self._authenticate(conn, state, line)
        try:
            cmd = decode_command(line)
        except CommandInvalid as exc:
            self._send(conn, error_reply(exc.request_id, exc))
            return True
        try:
            reply: msgspec.Struct = OkReply(id=cmd.id, result=self._handler(cmd))
        except Exception as exc:  # a handler bug must not kill the channel
            reply = error_reply(cmd.id, exc)
        self._send(conn, reply)
        return True

    def _authenticate(self, conn: socket.socket, state: dict[str, Any], line: bytes) -> bool:
        try:
            answer = _AUTH.decode(line)
        except msgspec.DecodeError:
            answer = None
        good = isinstance(answer, AuthAnswer) and hmac.compare_digest(
            answer.hmac, _mac(self.key, state["nonce"])
        )
        if not good:
            self.rejected += 1
            refusal = AuthReply(
                ok=False, error="authentication failed", code=ErrorCode.UNAUTHORIZED
            )
            self._send(conn, refusal)
            return False
        state["auth"] = True
        self.connections += 1
        self._send(conn, AuthReply(ok=True))
        return True


class ChannelClient:
    """Blocking client; thread-safe (one request at a time)."""

    def __init__(self, data_dir: str | Path, timeout_s: float = 3.0) -> None:
        self.data_dir = Path(data_dir)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""
        self._next_id = 1
        self._lock = threading.Lock()

    def connect(self) -> None:
        """Connect and authenticate; ChannelUnavailable (or one of its subclasses) if not."""
        try:
            key = key_for(self.data_dir)
        except (OSError, ValueError) as exc:  # ValueError: a key file being written
            raise ChannelUnavailable(f"controller not reachable: no channel key ({exc})") from None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout_s)
        try:
            sock.connect(address_for(self.data_dir))
        except OSError as exc:
            sock.close()
            raise ChannelUnavailable(f"controller not reachable: {exc.strerror or exc}") from None
        self._sock, self._buf = sock, b""
        try:
            self._handshake(key)
        except OSError as exc:
            self.close()
            raise ChannelUnavailable(f"controller channel failed: {exc}") from None
        except BaseException:
            self.close()
            raise

    def _handshake(self, key: bytes) -> None:
        try:
            hello = _CHALLENGE.decode(self._recv())
        except msgspec.DecodeError:
            raise ChannelUnavailable("controller sent a malformed challenge") from None
        versions = (hello.version, hello.channel)
        if versions != (SCHEMA_VERSION, CHANNEL_VERSION):
            raise ChannelSchemaMismatch(
                f"controller speaks schema {hello.version} (channel {hello.channel}), "
                f"this side {SCHEMA_VERSION} (channel {CHANNEL_VERSION})"
            )
        self._sendline(encode(AuthAnswer(hmac=_mac(key, bytes.fromhex(hello.nonce)))))
        try:
            auth = _AUTH_REPLY.decode(self._recv())
        except msgspec.DecodeError:
            auth = AuthReply(ok=False)
        if not auth.ok:
            raise ChannelKeyRefused("controller refused the channel key")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> ChannelClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def _sendline(self, data: bytes) -> None:
        assert self._sock is not None
        self._sock.sendall(data)

    def _recv(self) -> bytes:
        """The next line from the controller (OSError on a socket failure or timeout)."""
        assert self._sock is not None
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ChannelUnavailable("controller closed the channel")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line

    def _exchange(self, data: bytes) -> Reply:
        """Send one request line and read its reply; ChannelUnavailable on any transport or
        decoding failure (the connection is closed then)."""
        if self._sock is None:
            self.connect()
        try:
            self._sendline(data)
            reply: Reply = _REPLY.decode(self._recv())
        except (OSError, msgspec.DecodeError) as exc:
            self.close()
            raise ChannelUnavailable(f"controller channel failed: {exc}") from None
        except ChannelUnavailable:
            self.close()
            raise
        if not reply.ok:
            raise command_error(reply.code, reply.error or "request refused")
        return reply

    def request(self, type_: str, **fields: Any) -> dict[str, Any]:
        """Send one request; its result as a dict. ChannelUnavailable, or the CommandError
        subclass of the controller's error code with its reason."""
        with self._lock:
            rid = self._next_id
            self._next_id += 1
            msg = {"id": rid, "type": type_, **fields}
            reply = self._exchange(encode(msg))
            try:
                result = _ANY.decode(reply.result)
            except msgspec.DecodeError as exc:
                raise ChannelUnavailable(f"controller sent a malformed reply: {exc}") from None
            return result if isinstance(result, dict) else {"value": result}

    def call(self, request: Request, result: type[R] | None = None) -> Any:
        """Send a typed request (its id is replaced by the channel's); its typed result
        (`RESULTS` of its type, or `result`). Raises as `request` does."""
        with self._lock:
            rid = self._next_id
            self._next_id += 1
            request = msgspec.structs.replace(request, id=rid)
            kind = str(request.__struct_config__.tag)
            reply = self._exchange(encode(request))
            want = result or RESULTS[kind]
            try:
                return decode_as(reply.result, want)
            except msgspec.DecodeError as exc:
                raise ChannelUnavailable(f"controller sent a malformed reply: {exc}") from None

    def answers(self) -> bool:
        """Whether the controller answers a ping now; False on any channel failure (none
        listening yet, a half-written key file, a refused handshake)."""
        try:
            self.request("ping")
            return True
        except ChannelError:
            return False

    def send_raw(self, data: bytes) -> dict[str, Any]:
        """Send raw bytes (tests of the controller's validation); the reply as a dict."""
        with self._lock:
            if self._sock is None:
                self.connect()
            self._sendline(data)
            reply = _ANY.decode(self._recv())
            assert isinstance(reply, dict)
            return reply


__all__ = [
    "ChannelClient",
    "ChannelError",
    "ChannelKeyRefused",
    "ChannelSchemaMismatch",
    "ChannelServer",
    "ChannelUnavailable",
    "CommandBusy",
    "CommandError",
    "CommandInternal",
    "CommandInvalid",
    "CommandRefused",
    "InputError",
    "key_for",
]
