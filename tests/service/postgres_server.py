"""A throw-away PostgreSQL server for the replica tests: ``initdb`` + ``pg_ctl`` in a temp folder, on a free
loopback port, trust authentication, no Unix socket.

PostgreSQL refuses to run as root; tests run as root in CI, so the server then runs as the ``postgres`` user
(Debian's ``postgresql`` package makes it; ``scripts/setup.sh`` installs that package), else as ``nobody``.
Anything missing is an error that says what to install, never a skip.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import psycopg


class PostgresUnavailable(RuntimeError):
    pass


def find_bindir() -> Path:
    """The folder of ``initdb`` and ``pg_ctl``: $POSEBANK_TEST_PG_BINDIR, PATH, or Debian's newest
    /usr/lib/postgresql/<version>/bin."""
    candidates = [os.environ.get("POSEBANK_TEST_PG_BINDIR", "")]
    on_path = shutil.which("initdb")
    if on_path:
        candidates.append(str(Path(on_path).parent))
    candidates += sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name),
                         reverse=True)
    for candidate in candidates:
        if candidate and (Path(candidate) / "initdb").is_file() and (Path(candidate) / "pg_ctl").is_file():
            return Path(candidate)
    raise PostgresUnavailable("PostgreSQL's initdb/pg_ctl not found (PATH, /usr/lib/postgresql/*/bin); install "
                              "Debian's postgresql package (bash scripts/setup.sh does) or set "
                              "POSEBANK_TEST_PG_BINDIR")


def _server_user() -> str | None:
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            pwd.getpwnam(name)
            return name
        except KeyError:
            continue
    raise PostgresUnavailable("running as root, and neither a 'postgres' nor a 'nobody' user exists to run "
                              "PostgreSQL as (initdb refuses root)")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class PostgresServer:
    """``start()`` it, ``create_database()`` per test, ``stop()`` at the end."""

    def __init__(self) -> None:
        self.bindir = find_bindir()
        self.user = _server_user()
        self.root = Path(tempfile.mkdtemp(prefix="posebank-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = _free_port()
        self._databases = 0

    def _run(self, *args: str) -> None:
        command = [str(self.bindir / args[0]), *args[1:]]
        if self.user is not None:
            command = ["runuser", "-u", self.user, "--", *command]
        try:
            result = subprocess.run(command, cwd=self.root, capture_output=True, text=True, timeout=120,
                                    env={**os.environ, "LC_ALL": "C.UTF-8", "LANG": "C.UTF-8"})
        except (OSError, subprocess.TimeoutExpired) as exc:  # runuser missing, a hung server...
            raise PostgresUnavailable(f"{' '.join(command)}: {exc}") from exc
        if result.returncode != 0:
            log = self.log.read_text()[-2000:] if self.log.exists() else ""
            raise PostgresUnavailable(f"{' '.join(command)} failed ({result.returncode}):\n{result.stdout}"
                                      f"{result.stderr}{log}")

    def start(self) -> None:
        """Make the cluster (the first time) and start the server on ``port``."""
        if not self.data.exists():
            if self.user is not None:
                entry = pwd.getpwnam(self.user)
                os.chown(self.root, entry.pw_uid, entry.pw_gid)
            self._run("initdb", "-D", str(self.data), "-U", "posebank", "--auth=trust", "-E", "UTF8", "--no-sync",
                      "--locale=C")
        options = (f"-c listen_addresses=127.0.0.1 -p {self.port} -c unix_socket_directories='' -c fsync=off "
                   "-c synchronous_commit=off -c full_page_writes=off")
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60", "-o", options, "start")

    @property
    def url(self) -> str:
        return f"postgresql://posebank@127.0.0.1:{self.port}/postgres"

    def create_database(self) -> str:
        """A new empty database on this server; its URL."""
        self._databases += 1
        name = f"posebank_test_{self._databases}"
        with psycopg.connect(self.url, autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return f"postgresql://posebank@127.0.0.1:{self.port}/{name}"

    def kill(self) -> None:
        """Stop the server at once, as a crash would (``start()`` brings it back with its data)."""
        self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")

    def stop(self) -> None:
        try:
            if (self.data / "postmaster.pid").exists():
                self.kill()
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
