"""A throwaway PostgreSQL server for the test suite (and benchmarks): initdb in a temp dir,
listening on 127.0.0.1 only, on a free port, trust authentication, fsync off.

    with PostgresServer.start() as server:
        url = server.create_database()      # postgresql+psycopg://postgres@127.0.0.1:PORT/db_1
        ...
        server.drop_database(url)

PostgreSQL refuses to run as root: when the tests run as root, initdb and the server run as
the `postgres` system user (`runuser -u postgres --`), in a temp dir that user owns.
"""

from __future__ import annotations

import atexit
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import psycopg
from psycopg import sql

SUPERUSER = "postgres"
PG_BIN_ENV = "PHRILAB_PG_BIN"


def find_pg_bin() -> Path | None:
    """Folder with initdb/pg_ctl: $PHRILAB_PG_BIN, else the newest /usr/lib/postgresql/*/bin."""
    override = os.environ.get(PG_BIN_ENV)
    candidates = [Path(override)] if override else []
    versions = sorted(
        Path("/usr/lib/postgresql").glob("*/bin"),
        key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
        reverse=True,
    )
    candidates += versions
    for folder in candidates:
        if (folder / "initdb").is_file() and (folder / "pg_ctl").is_file():
            return folder
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PostgresServer:
    """A running throwaway server. `stop()` (or leaving the `with` block) removes everything."""

    def __init__(self, bin_dir: Path, root: Path, port: int, run_as: str | None) -> None:
        self.bin_dir = bin_dir
        self.root = root
        self.port = port
        self.run_as = run_as
        self.data_dir = root / "data"
        self.log_file = root / "postgres.log"
        self._names = itertools.count(1)
        self._stopped = False

    @classmethod
    def start(cls, bin_dir: Path | None = None, attempts: int = 3) -> PostgresServer:
        """initdb and start a server; raises RuntimeError with the server log if it fails."""
        bin_dir = bin_dir or find_pg_bin()
        if bin_dir is None:
            raise FileNotFoundError("PostgreSQL binaries (initdb, pg_ctl) not found")
        run_as = None
        if os.geteuid() == 0:
            try:
                pwd.getpwnam(SUPERUSER)
            except KeyError:
                raise RuntimeError(
                    "tests run as root and PostgreSQL refuses root, but there is no "
                    f"'{SUPERUSER}' system user to run it as (install Debian's postgresql)"
                ) from None
            run_as = SUPERUSER
        root = Path(tempfile.mkdtemp(prefix="phrilab-pg-"))
        if run_as is not None:
            shutil.chown(root, user=run_as)
        last_error: Exception | None = None
        for _ in range(attempts):  # another process may grab the free port before we bind it
            server = cls(bin_dir, root, _free_port(), run_as)
            try:
                server._init_and_start()
            except Exception as exc:  # retried, then reported with the log
                last_error = exc
                server._stop_server()
                continue
            atexit.register(server.stop)  # belt and braces: the fixture also stops it
            return server
        shutil.rmtree(root, ignore_errors=True)
        raise RuntimeError(f"could not start PostgreSQL: {last_error}")

    # -------------------------------------------------------------------- databases

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def create_database(self, prefix: str = "test") -> str:
        """A new, empty database; returns its SQLAlchemy URL."""
        name = f"{prefix}_{os.getpid()}_{next(self._names)}"
        with self._admin() as conn:
            conn.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
        return self.url(name)

    def drop_database(self, url: str) -> None:
        name = url.rsplit("/", 1)[1]
        with self._admin() as conn:
            conn.execute(
                sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name))
            )

    def _admin(self) -> psycopg.Connection:
        return psycopg.connect(
            host="127.0.0.1", port=self.port, user=SUPERUSER, dbname="postgres", autocommit=True
        )

    # -------------------------------------------------------------------- lifecycle

    def _run(self, args: Sequence[str], timeout_s: float = 60.0) -> None:
        command = [str(self.bin_dir / args[0]), *args[1:]]
        if self.run_as is not None:
            command = ["runuser", "-u", self.run_as, "--", *command]
        done = subprocess.run(
            command, capture_output=True, text=True, timeout=timeout_s, cwd=self.root, check=False
        )
        if done.returncode != 0:
            raise RuntimeError(
                f"{args[0]} failed ({done.returncode}): {done.stderr.strip()}{self._log_tail()}"
            )

    def _init_and_start(self) -> None:
        if not (self.data_dir / "PG_VERSION").exists():
            shutil.rmtree(self.data_dir, ignore_errors=True)
            self._run(
                [
                    "initdb",
                    "-D",
                    str(self.data_dir),
                    "-U",
                    SUPERUSER,
                    "--auth=trust",
                    "--encoding=UTF8",
                    "--locale=C",
                    "--no-sync",
                ]
            )
        options = (
            f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} "
            "-c fsync=off -c synchronous_commit=off -c full_page_writes=off "
            "-c max_connections=50"
        )
        self._run(
            [
                "pg_ctl",
                "-D",
                str(self.data_dir),
                "-l",
                str(self.log_file),
                "-o",
                options,
                "-w",
                "-t",
                "60",
                "start",
            ]
        )
        deadline = time.monotonic() + 30.0
        while True:  # pg_ctl -w waits for the socket; make sure TCP answers too
            try:
                with self._admin():
                    return
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def _stop_server(self) -> None:
        if (self.data_dir / "postmaster.pid").exists():
            try:
                self._run(["pg_ctl", "-D", str(self.data_dir), "-m", "immediate", "-w", "stop"])
            except (RuntimeError, subprocess.TimeoutExpired):
                pass

    def stop(self) -> None:
        """Stop the server and delete its files (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        self._stop_server()
        shutil.rmtree(self.root, ignore_errors=True)

    def _log_tail(self, n_lines: int = 20) -> str:
        try:
            lines = self.log_file.read_text(errors="replace").splitlines()[-n_lines:]
        except OSError:
            return ""
        return "\nserver log:\n" + "\n".join(lines) if lines else ""

    def __enter__(self) -> PostgresServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
