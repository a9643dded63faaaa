"""SQLite schema for objects and their build jobs (stdlib ``sqlite3``).

One connection is shared by the API threads and the job worker; sqlite3 connections are not safe for
concurrent use, so every statement runs under ``Database.lock``. The schema version lives in
``PRAGMA user_version`` so a later release can migrate forwards (and refuses a newer file than it knows).
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any, Protocol

SCHEMA_VERSION = 2

_SCHEMA_V1 = """
CREATE TABLE objects (
    id               TEXT PRIMARY KEY,
    name             TEXT NOT NULL,
    status           TEXT NOT NULL,          -- queued | rendering | embedding | ready | failed | stale
    reason           TEXT,                   -- why failed / stale
    progress         REAL NOT NULL DEFAULT 0,
    mesh_ext         TEXT NOT NULL,
    units            TEXT,                   -- mm | cm | m (given or inferred; NULL in rows before v2)
    views            TEXT NOT NULL,
    inplane_step_deg REAL NOT NULL,
    template_count   INTEGER NOT NULL DEFAULT 0,
    model_hash       TEXT,                   -- feature model the bank was built with
    created_at       REAL NOT NULL,
    updated_at       REAL NOT NULL
);
CREATE TABLE jobs (
    id          TEXT PRIMARY KEY,
    object_id   TEXT NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    status      TEXT NOT NULL,               -- queued | rendering | embedding | done | failed | cancelled
    reason      TEXT,
    progress    REAL NOT NULL DEFAULT 0,
    created_at  REAL NOT NULL,
    started_at  REAL,
    finished_at REAL
);
CREATE INDEX jobs_object ON jobs(object_id);
"""
# v2: what the service understood of the mesh (JSON: units, size, counts, appearance) and warnings (JSON list)
_MIGRATE_V2 = """
ALTER TABLE objects ADD COLUMN mesh_info TEXT;
ALTER TABLE objects ADD COLUMN warnings TEXT;
"""


class SqlDatabase(Protocol):
    """What ``Repository`` uses of a database: SQLite's ``Database`` here and PostgreSQL's ``PostgresDatabase``
    (``store.postgres``) both offer it, so the repository depends on neither module's class."""

    def transaction(self) -> AbstractContextManager[Any]:
        """One transaction: the connection it runs on; committed on leaving, rolled back on an exception."""
        ...

    def notify(self, conn: Any, payload: str) -> None:
        """Send a change notice once ``conn``'s transaction commits (a no-op for one box)."""
        ...

    def query(self, sql: str, params: tuple | dict = ()) -> list[Any]:
        """Rows of one read-only statement."""
        ...


class SchemaTooNew(RuntimeError):
    pass


class Database:
    """A locked sqlite3 connection with the posebank schema applied."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # check_same_thread=False: the connection is shared across threads, serialised by self.lock.
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._conn.row_factory = sqlite3.Row
        self.lock = threading.RLock()
        with self.lock:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            self._conn.execute("PRAGMA synchronous=NORMAL")
            self._migrate()

    def _migrate(self) -> None:
        version = self._conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise SchemaTooNew(
                f"{self.path} has schema version {version}; this posebank knows up to {SCHEMA_VERSION}"
            )
        # One script per step, so the tables and the version land together (executescript commits first).
        if version == 0:
            self._conn.executescript(f"BEGIN;{_SCHEMA_V1}PRAGMA user_version = 1;COMMIT;")
            version = 1
        if version == 1:
            self._conn.executescript(f"BEGIN;{_MIGRATE_V2}PRAGMA user_version = 2;COMMIT;")

    @property
    def user_version(self) -> int:
        with self.lock:
            return self._conn.execute("PRAGMA user_version").fetchone()[0]

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        with self.lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def notify(self, conn: object, payload: str) -> None:
        """Change notices are for other replicas (``postgres.PostgresDatabase``); one SQLite file has none."""

    def query(self, sql: str, params: tuple | dict = ()) -> list[sqlite3.Row]:
        with self.lock:
            return self._conn.execute(sql, params).fetchall()

    def close(self) -> None:
        with self.lock:
            self._conn.close()
