"""Shared fixtures. Database tests run on SQLite and on a real PostgreSQL server that this
file starts once per test session (see tests/pg.py).

- `pg_server` / `pg_url`: the session's PostgreSQL server / its maintenance database URL
  (skipped only when the PostgreSQL binaries are missing; `make test` installs them).
- `db_url`: an empty database, once per backend (`sqlite`, `postgres` marked `postgres`).
- `engine`, `dbsession`: that database migrated to head, an engine and a session on it.
- `clean_environment`: no PHRILAB_* variables, an empty working directory (settings tests).
- a watchdog on every `browser` test: past BROWSER_DEADLINE_S its Chromium is killed, so a
  page that never answers fails the test instead of stalling the run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:  # imported in the fixtures: tests that need no database do not pay for them
    from pg import PostgresServer
    from sqlalchemy import Engine
    from sqlalchemy.orm import Session


# Below pytest-timeout's 300 s, whose SIGALRM Playwright's event loop swallows.
BROWSER_DEADLINE_S = 270.0


@pytest.fixture(autouse=True)
def _browser_watchdog(request: pytest.FixtureRequest) -> Iterator[None]:
    if request.node.get_closest_marker("browser") is None:
        yield
        return
    import threading

    from phrilab.browser import kill_browsers

    killed: list[int] = []
    timer = threading.Timer(BROWSER_DEADLINE_S, lambda: killed.append(kill_browsers()))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
    if killed:
        pytest.fail(
            f"browser watchdog: the test ran past {BROWSER_DEADLINE_S:.0f} s; "
            f"{killed[0]} Chromium process(es) killed"
        )


@pytest.fixture
def browser() -> Iterator[object]:
    """Debian's Chromium through Playwright (phrilab.browser.chromium) for one test; skipped
    where it is not installed."""
    import shutil

    from phrilab.browser import chromium

    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (scripts/system-deps.sh)")
    with chromium() as b:
        yield b


@pytest.fixture
def clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No PHRILAB_* variables and an empty working directory (no stray .env): the settings
    are the defaults and what the test sets."""
    import os

    for key in list(os.environ):
        if key.startswith("PHRILAB_"):
            monkeypatch.delenv(key)
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    from pg import PostgresServer, find_pg_bin

    bin_dir = find_pg_bin()
    if bin_dir is None:
        pytest.skip("PostgreSQL binaries not found (/usr/lib/postgresql/*/bin/initdb)")
    server = PostgresServer.start(bin_dir)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def pg_url(pg_server: PostgresServer) -> str:
    """URL of the server's `postgres` database (create your own with pg_server)."""
    return pg_server.url()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """URL of a new, empty database on each backend."""
    from server.settings import sqlite_url

    if request.param == "sqlite":
        yield sqlite_url(tmp_path / "phrilab.db")
        return
    server: PostgresServer = request.getfixturevalue("pg_server")
    url = server.create_database()
    try:
        yield url
    finally:
        server.drop_database(url)


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    """Engine on `db_url`, migrated to the newest revision."""
    from server.db import make_engine
    from server.migrate import upgrade

    upgrade(db_url)
    engine = make_engine(db_url)
    try:
        yield engine
    finally:
        engine.dispose()


@pytest.fixture
def dbsession(engine: Engine) -> Iterator[Session]:
    from server.db import make_sessionmaker

    with make_sessionmaker(engine)() as session:
        yield session


# ---------------------------------------------------------------------------- phrilab serve
# A real `phrilab serve` in a subprocess (with its controller process), for the end-to-end,
# browser and CLI tests. `serve_process(data_dir, database_url, ...)` returns a started
# ServeProcess; every one still running at the end of the test is stopped.


class ServeProcess:
    """`phrilab serve` in a subprocess, on a free port, with a known operator token."""

    TOKEN = "test-operator-token"

    def __init__(
        self,
        data_dir: Path,
        database_url: str | None = None,
        *,
        extra: list[str] | None = None,
        token: str | None = TOKEN,
        port: int | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        import socket

        if port is None:
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", 0))
                port = int(probe.getsockname()[1])
        self.port = port
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.token = token
        self.env = dict(env or {})
        """PHRILAB_* variables of its own (the test's environment's are not passed on)."""
        self.extra = (
            extra
            if extra is not None
            else [
                "--sim-participant",
                "fast",
                "--time-scale",
                "4",
                "--no-realtime",
            ]
        )
        self.base_url = f"http://127.0.0.1:{port}"
        self.proc: object = None
        self.starts = 0

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def argv(self) -> list[str]:
        import sys

        argv = [
            sys.executable,
            "-m",
            "phrilab",
            "serve",
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            *self.extra,
        ]
        if self.database_url:
            argv += ["--database-url", self.database_url]
        return argv

    def start(self, timeout_s: float = 60.0, wait_controller: bool = True) -> ServeProcess:
        import os
        import subprocess
        import time

        import httpx

        env = {k: v for k, v in os.environ.items() if not k.startswith("PHRILAB_")}
        if self.token is not None:
            env["PHRILAB_OPERATOR_TOKEN"] = self.token
        env.update(self.env)
        self.starts += 1
        self.out_path = self.data_dir.parent / f"serve-{self.port}-{self.starts}.out"
        self.err_path = self.data_dir.parent / f"serve-{self.port}-{self.starts}.err"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            proc = subprocess.Popen(
                self.argv(), stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env
            )
        self.proc = proc
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"phrilab serve exited with {proc.returncode}:\n{self.logs()}")
            try:
                if httpx.get(self.base_url + "/api/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"phrilab serve did not come up:\n{self.logs()}")
            time.sleep(0.1)
        if wait_controller:
            self.wait_controller(deadline - time.monotonic())
        return self

    def wait_controller(self, timeout_s: float = 30.0) -> dict:
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            state = self.client().get("/api/controller").json()
            if state["reachable"] and state["status"] is not None:
                return state
            if time.monotonic() > deadline:
                raise RuntimeError(f"the controller did not come up: {state}\n{self.logs()}")
            time.sleep(0.1)

    def client(self):  # -> httpx.Client, closed when the fixture ends
        import httpx

        if getattr(self, "_client", None) is None:
            self._client = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=15.0)
        return self._client

    def close_client(self) -> None:
        if getattr(self, "_client", None) is not None:
            self._client.close()
            self._client = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None  # type: ignore[attr-defined]

    def signal(self, sig: int, timeout_s: float = 30.0) -> int:
        """Send `sig` and wait for the exit; the exit code."""
        proc = self.proc
        assert proc is not None
        proc.send_signal(sig)  # type: ignore[attr-defined]
        return int(proc.wait(timeout=timeout_s))  # type: ignore[attr-defined]

    def kill(self) -> None:
        import signal

        self.signal(signal.SIGKILL)

    def logs(self) -> str:
        parts = []
        for path in (getattr(self, "out_path", None), getattr(self, "err_path", None)):
            if path is not None and path.exists():
                parts.append(path.read_text(errors="replace"))
        log = self.data_dir / "logs" / "controller.log"
        if log.exists():
            parts.append("controller.log:\n" + log.read_text(errors="replace")[-3000:])
        return "\n".join(parts)

    def output(self) -> str:
        path = getattr(self, "out_path", None)
        return path.read_text(errors="replace") if path is not None and path.exists() else ""


@pytest.fixture
def serve_process(tmp_path: Path) -> Iterator:
    """Factory of started `phrilab serve` subprocesses, stopped (SIGINT, then SIGKILL) after."""
    import signal
    import subprocess

    made: list[ServeProcess] = []

    def make(
        database_url: str | None = None, data_dir: Path | None = None, **kwargs: object
    ) -> ServeProcess:
        start = kwargs.pop("start", True)
        server = ServeProcess(data_dir or tmp_path / "data", database_url, **kwargs)  # type: ignore[arg-type]
        made.append(server)
        if not start:
            return server
        return server.start(wait_controller="--no-controller" not in server.extra)

    yield make
    for server in made:
        server.close_client()
        if server.running:
            try:
                server.signal(signal.SIGINT, timeout_s=20.0)
            except subprocess.TimeoutExpired:
                server.kill()
