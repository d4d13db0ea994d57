"""The command channel: a local socket between the server (client) and the controller.

Newline-delimited JSON (see controller.wire). A connection proves it holds the data dir's key
without sending it: the controller sends a random nonce, the client answers with
HMAC-SHA256(key, nonce). The key is generated per data dir (`controller.key`, mode 0600).

    with ChannelClient(data_dir) as c:
        c.request("ping")
        c.request("arm", trial_id=7, condition={...}, target_depth_m=0.005)
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import selectors
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controller.errors import InputError, PhrilabError
from controller.realtime import demote_current_thread
from controller.wire import MAX_MESSAGE_BYTES, SCHEMA_VERSION, Command, parse_command

KEY_FILE = "controller.key"
SOCKET_FILE = "controller.sock"


class ChannelError(PhrilabError):
    """The controller refused a request or could not be reached."""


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


Handler = Callable[[Command], dict[str, Any]]


class ChannelServer:
    """Serves requests in a background thread; `handler` runs there and returns the result
    (or raises InputError/PhrilabError, which becomes the reply's error)."""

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
        self._send(conn, {"type": "challenge", "nonce": nonce.hex(), "version": SCHEMA_VERSION})

    def _send(self, conn: socket.socket, msg: dict[str, Any]) -> None:
        data = json.dumps(msg, allow_nan=False).encode() + b"\n"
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
            self._send(conn, {"id": None, "ok": False, "error": "message too large"})
            self._drop(conn)
            return
        while b"\n" in state["buf"]:
            line, state["buf"] = state["buf"].split(b"\n", 1)
            if not self._line(conn, state, line):
                self._drop(conn)
                return

    def _line(self, conn: socket.socket, state: dict[str, Any], line: bytes) -> bool:
        try:
            msg = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            self._send(conn, {"id": None, "ok": False, "error": "malformed JSON"})
            return state["auth"]
        if not state["auth"]:
            good = isinstance(msg, dict) and hmac.compare_digest(
                str(msg.get("hmac", "")), _mac(self.key, state["nonce"])
            )
            if not good:
                self.rejected += 1
                self._send(conn, {"type": "auth", "ok": False, "error": "authentication failed"})
                return False
            state["auth"] = True
            self.connections += 1
            self._send(conn, {"type": "auth", "ok": True})
            return True
        rid = msg.get("id") if isinstance(msg, dict) else None
        try:
            cmd = parse_command(msg)
            result = self._handler(cmd)
            reply: dict[str, Any] = {"id": cmd.id, "ok": True, "result": result}
        except PhrilabError as exc:
            reply = {"id": rid, "ok": False, "error": str(exc)}
        except Exception as exc:  # a handler bug must not kill the channel
            reply = {"id": rid, "ok": False, "error": f"internal error: {exc!r}"}
        self._send(conn, reply)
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
        key = key_for(self.data_dir)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout_s)
        try:
            sock.connect(address_for(self.data_dir))
        except OSError as exc:
            sock.close()
            raise ChannelError(f"controller not reachable: {exc.strerror or exc}") from None
        self._sock, self._buf = sock, b""
        hello = self._recv()
        if hello.get("version") != SCHEMA_VERSION:
            self.close()
            raise ChannelError(
                f"controller speaks schema {hello.get('version')}, this server {SCHEMA_VERSION}"
            )
        self._sendmsg({"hmac": _mac(key, bytes.fromhex(hello["nonce"]))})
        if not self._recv().get("ok"):
            self.close()
            raise ChannelError("controller refused the channel key")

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

    def _sendmsg(self, msg: dict[str, Any]) -> None:
        assert self._sock is not None
        self._sock.sendall(json.dumps(msg, allow_nan=False).encode() + b"\n")

    def _recv(self) -> dict[str, Any]:
        assert self._sock is not None
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ChannelError("controller closed the channel")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        msg = json.loads(line)
        if not isinstance(msg, dict):
            raise ChannelError("controller sent a malformed reply")
        return msg

    def request(self, type_: str, **fields: Any) -> dict[str, Any]:
        """Send one request; the result, or ChannelError with the controller's reason."""
        with self._lock:
            if self._sock is None:
                self.connect()
            rid = self._next_id
            self._next_id += 1
            try:
                self._sendmsg({"id": rid, "type": type_, **fields})
                reply = self._recv()
            except (OSError, ValueError) as exc:
                self.close()
                raise ChannelError(f"controller channel failed: {exc}") from None
            if not reply.get("ok"):
                raise ChannelError(str(reply.get("error", "request refused")))
            result = reply.get("result", {})
            return result if isinstance(result, dict) else {"value": result}

    def answers(self) -> bool:
        """Whether the controller answers a ping now; False on any channel failure (none
        listening yet, a half-written key file, a refused handshake)."""
        try:
            self.request("ping")
            return True
        except (ChannelError, OSError, ValueError):
            return False

    def send_raw(self, data: bytes) -> dict[str, Any]:
        """Send raw bytes (tests of the controller's validation); the reply."""
        with self._lock:
            if self._sock is None:
                self.connect()
            assert self._sock is not None
            self._sock.sendall(data)
            return self._recv()


__all__ = ["ChannelClient", "ChannelError", "ChannelServer", "InputError", "key_for"]
