"""PostgreSQL for several replicas: the objects and jobs tables (the same columns as ``db.py``'s SQLite schema,
plus each job's lease), the build queue's claims, and change notices (``LISTEN/NOTIFY``).

``PostgresDatabase`` offers what ``Repository`` uses of ``Database`` (``transaction``, ``query``, ``notify``),
so one repository serves both. Each transaction borrows a connection from a bounded pool (API threads, the
build worker and its heartbeat do not wait on each other's transactions); a transaction opened inside another
on the same thread joins it, so the build queue can hold a job's row lock while the repository marks its object
ready.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, cast

import psycopg
from psycopg.rows import dict_row
from psycopg_pool import ConnectionPool, PoolTimeout

from service.errors import StoreUnavailable
from service.store.repository import FAILED, INTERRUPTED_REASON, BuildJob, Repository

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
CHANNEL = "posebank_objects"
# pg_advisory_xact_lock key: replicas starting together migrate one at a time.
_MIGRATION_LOCK = 0x706F7365  # "pose"
Row = dict[str, Any]
_NOW = "extract(epoch from clock_timestamp())"  # the database's clock: replicas' clocks may disagree

_SCHEMA_V1 = """
CREATE TABLE objects (
    id               TEXT PRIMARY KEY,
    name             TEXT NOT NULL,
    status           TEXT NOT NULL,
    reason           TEXT,
    progress         DOUBLE PRECISION NOT NULL DEFAULT 0,
    mesh_ext         TEXT NOT NULL,
    units            TEXT,
    views            TEXT NOT NULL,
    inplane_step_deg DOUBLE PRECISION NOT NULL,
    template_count   INTEGER NOT NULL DEFAULT 0,
    model_hash       TEXT,
    created_at       DOUBLE PRECISION NOT NULL,
    updated_at       DOUBLE PRECISION NOT NULL,
    mesh_info        TEXT,
    warnings         TEXT
);
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    object_id        TEXT NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    status           TEXT NOT NULL,
    reason           TEXT,
    progress         DOUBLE PRECISION NOT NULL DEFAULT 0,
    created_at       DOUBLE PRECISION NOT NULL,
    started_at       DOUBLE PRECISION,
    finished_at      DOUBLE PRECISION,
    lease_owner      TEXT,               -- the worker building it (host:pid:random)
    lease_expires_at DOUBLE PRECISION,   -- epoch seconds on the database's clock
    attempts         INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX jobs_object ON jobs(object_id);
CREATE INDEX jobs_open ON jobs(created_at) WHERE finished_at IS NULL;
CREATE TABLE posebank_schema (version INTEGER NOT NULL);
"""


class _Connection:
    """A psycopg connection that takes the repository's ``?`` placeholders."""

    def __init__(self, conn: psycopg.Connection[Row]):
        self._conn = conn

    def execute(self, sql: str, params: tuple | dict = ()) -> psycopg.Cursor[Row]:
        # No parameters: psycopg then sends the text as is (a schema script of several statements included).
        return self._conn.execute(sql.replace("?", "%s"), params or None)


class PostgresDatabase:
    """A bounded pool of connections to one PostgreSQL database with the posebank schema applied.

    A transaction borrows one connection for its length, so a replica holds at most ``pool_size`` connections
    (plus one per ``connect()``: the change listener's); PostgreSQL's ``max_connections`` bounds replicas ×
    (pool_size + 1). Start-up fails loudly when the database cannot be reached within ``connect_timeout_s``,
    and so does a transaction that waits longer than that for a connection.
    """

    def __init__(self, url: str, *, pool_size: int = 8, connect_timeout_s: float = 10.0):
        self.url = url
        self._connect_timeout_s = connect_timeout_s
        self._local = threading.local()  # the connection of this thread's open transaction, if any
        self._dedicated: list[psycopg.Connection[Row]] = []
        self._dedicated_lock = threading.Lock()
        self._pool = ConnectionPool(
            url, min_size=1, max_size=pool_size, open=False, name="posebank", timeout=connect_timeout_s,
            kwargs={"autocommit": True, "row_factory": dict_row, "connect_timeout": int(connect_timeout_s)},
            check=ConnectionPool.check_connection)  # a connection broken by a database restart is replaced
        self._pool.open(wait=True, timeout=connect_timeout_s)
        try:
            self._migrate()
        except BaseException:
            self._pool.close()
            raise

    def _migrate(self) -> None:
        with self.transaction() as conn:
            conn.execute("SELECT pg_advisory_xact_lock(?)", (_MIGRATION_LOCK,))
            present = conn.execute("SELECT to_regclass('posebank_schema') IS NOT NULL AS present").fetchall()
            if not present[0]["present"]:
                conn.execute(_SCHEMA_V1)
                conn.execute("INSERT INTO posebank_schema (version) VALUES (?)", (SCHEMA_VERSION,))
            version = conn.execute("SELECT version FROM posebank_schema").fetchall()[0]["version"]
            if version > SCHEMA_VERSION:
                raise RuntimeError(f"the database has posebank schema version {version}; this posebank knows up "
                                   f"to {SCHEMA_VERSION}")

    def connect(self) -> psycopg.Connection[Row]:
        """A connection of its own, outside the pool (LISTEN needs one that stays open); closed by ``close()``."""
        conn: psycopg.Connection[Row] = psycopg.connect(self.url, autocommit=True, row_factory=dict_row,
                                                        connect_timeout=int(self._connect_timeout_s))
        with self._dedicated_lock:
            self._dedicated = [c for c in self._dedicated if not c.closed] + [conn]
        return conn

    @contextmanager
    def transaction(self) -> Iterator[_Connection]:
        """One transaction on a pooled connection; one already open on this thread is joined, not nested."""
        current = getattr(self._local, "conn", None)
        if current is not None:
            yield _Connection(current)
            return
        try:
            with self._pool.connection() as pooled:
                conn = cast("psycopg.Connection[Row]", pooled)  # its kwargs make dict rows
                self._local.conn = conn
                try:
                    with conn.transaction():
                        yield _Connection(conn)
                finally:
                    self._local.conn = None
        except (PoolTimeout, psycopg.OperationalError) as exc:
            raise StoreUnavailable(f"the database is unavailable; retry later ({exc})") from exc

    def query(self, sql: str, params: tuple | dict = ()) -> list[Row]:
        with self.transaction() as conn:
            return conn.execute(sql, params).fetchall()

    def notify(self, conn: Any, payload: str) -> None:
        """Tell every replica's listener, when the transaction commits."""
        conn.execute("SELECT pg_notify(?, ?)", (CHANNEL, payload))

    def close(self) -> None:
        self._pool.close()
        with self._dedicated_lock:
            dedicated, self._dedicated = self._dedicated, []
        for conn in dedicated:
            conn.close()


@dataclass(frozen=True)
class Claim(BuildJob):
    """A job this worker holds the lease on: the build it needs, and which claim of the job this is (1 = first)."""

    attempt: int


class LeaseLost(Exception):
    """The job was deleted, or its lease expired and another worker claimed it."""


class SharedBuildQueue:
    """The build queue in the ``jobs`` table: claims with ``FOR UPDATE SKIP LOCKED`` and a lease that the
    worker renews while it builds. An open job whose lease has expired can be claimed again; one that has been
    claimed ``max_attempts`` times is marked failed instead (a mesh that kills its worker would otherwise kill
    every replica in turn)."""

    def __init__(self, db: PostgresDatabase, repository: Repository, *, lease_s: float, max_attempts: int,
                 clock: Callable[[], float] | None = None):
        """``clock``: epoch seconds the leases are read and written against; None (the service): the
        database's own clock, which every replica shares whatever its own says. Tests pass one they move."""
        self.db = db
        self.repository = repository
        self.lease_s = lease_s
        self.max_attempts = max_attempts
        self.clock = clock

    def _now(self) -> tuple[str, tuple]:
        """The SQL for "now" and its parameter: the database's clock, or the injected one's reading."""
        return (_NOW, ()) if self.clock is None else ("?", (float(self.clock()),))

    def claim(self, worker: str) -> Claim | None:
        """The oldest open job nobody holds, now leased to ``worker``; None when there is none."""
        while True:
            now, at = self._now()
            with self.db.transaction() as conn:
                row = conn.execute(
                    "SELECT j.id AS job_id, j.object_id, j.attempts, o.name, o.mesh_ext, o.units, o.views,"
                    " o.inplane_step_deg FROM jobs j JOIN objects o ON o.id = j.object_id"
                    f" WHERE j.finished_at IS NULL AND (j.lease_expires_at IS NULL OR j.lease_expires_at < {now})"
                    " ORDER BY j.created_at LIMIT 1 FOR UPDATE OF j SKIP LOCKED", at).fetchone()
                if row is None:
                    return None
                if row["attempts"] >= self.max_attempts:
                    reason = (f"{INTERRUPTED_REASON}: its build was cut short {row['attempts']} time(s) "
                              f"(the replica building it stopped)")
                    log.warning("object %s: %s; marking it failed", row["object_id"], reason)
                    self.repository.set_object_status(object_id=row["object_id"], status=FAILED,
                                                      reason=reason)
                    continue
                conn.execute(f"UPDATE jobs SET lease_owner = ?, lease_expires_at = {now} + ?,"
                             " attempts = attempts + 1 WHERE id = ?", (worker, *at, self.lease_s, row["job_id"]))
                if row["attempts"]:
                    log.warning("object %s: claiming its build again (attempt %d), its lease expired",
                                row["object_id"], row["attempts"] + 1)
                return Claim(job_id=row["job_id"], object_id=row["object_id"], name=row["name"],
                             mesh_ext=row["mesh_ext"], units=row["units"], views=row["views"],
                             inplane_step_deg=row["inplane_step_deg"], attempt=row["attempts"] + 1)

    def renew(self, job_id: str, worker: str) -> bool:
        """Extend the lease; False when it is no longer ours (deleted, or claimed by another worker)."""
        now, at = self._now()
        with self.db.transaction() as conn:
            cursor = conn.execute(f"UPDATE jobs SET lease_expires_at = {now} + ? WHERE id = ? AND lease_owner = ?"
                                  " AND finished_at IS NULL", (*at, self.lease_s, job_id, worker))
            return cursor.rowcount == 1

    def release(self, job_id: str, worker: str) -> None:
        """Hand an unfinished job back at once (a graceful stop), without spending one of its attempts."""
        with self.db.transaction() as conn:
            conn.execute("UPDATE jobs SET lease_owner = NULL, lease_expires_at = NULL,"
                         " attempts = GREATEST(attempts - 1, 0) WHERE id = ? AND lease_owner = ?"
                         " AND finished_at IS NULL", (job_id, worker))

    @contextmanager
    def holding(self, job_id: str, worker: str) -> Iterator[None]:
        """A transaction that holds the job's row while the body runs, if ``worker`` still holds its lease
        (else ``LeaseLost``). Deleting the object waits for it, so a bank is never written into a deleted
        object's folder, and two workers never both finish one job."""
        with self.db.transaction() as conn:
            row = conn.execute("SELECT 1 AS held FROM jobs WHERE id = ? AND lease_owner = ? AND finished_at IS NULL"
                               " FOR UPDATE", (job_id, worker)).fetchone()
            if row is None:
                raise LeaseLost(job_id)
            yield

    def waiting(self) -> int:
        """Open jobs that no worker holds: the cluster's queue depth."""
        now, at = self._now()
        rows = self.db.query(f"SELECT COUNT(*) AS n FROM jobs WHERE finished_at IS NULL AND (lease_expires_at IS NULL"
                             f" OR lease_expires_at < {now})", at)
        return int(rows[0]["n"])


class ChangeListener:
    """A thread that LISTENs for change notices and calls ``on_notice(payload)`` for each, and
    ``on_notice(None)`` every ``resync_s`` and after a reconnect (a notice sent while disconnected is lost)."""

    def __init__(self, db: PostgresDatabase, on_notice: Callable[[str | None], None], resync_s: float):
        self.db = db
        self._on_notice = on_notice
        self._resync_s = resync_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="posebank-listen", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _call(self, payload: str | None) -> None:
        try:
            self._on_notice(payload)
        except StoreUnavailable as exc:  # retried at the next resync
            log.warning("handling change notice %r: %s", payload, exc.message)
        except Exception:  # a failed sync is retried at the next notice or resync
            log.exception("handling change notice %r failed", payload)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn = self.db.connect()
            except psycopg.Error as exc:
                log.warning("change listener cannot connect (%s); retrying", exc)
                self._stop.wait(1.0)
                continue
            try:
                conn.execute(f"LISTEN {CHANNEL}")
                self._call(None)  # whatever changed while we were not listening
                next_resync = time.monotonic() + self._resync_s
                while not self._stop.is_set():
                    # A short timeout so that stop() is seen within a second.
                    for notice in conn.notifies(timeout=min(1.0, self._resync_s)):
                        self._call(notice.payload)
                    if time.monotonic() >= next_resync:
                        self._call(None)
                        next_resync = time.monotonic() + self._resync_s
            except psycopg.Error as exc:
                if not self._stop.is_set():
                    log.warning("change listener lost its connection (%s); reconnecting", exc)
                    self._stop.wait(1.0)
            finally:
                conn.close()
