"""Keyword-only CRUD over the objects and jobs tables. Returns plain frozen records, never rows."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

from service.store.db import SqlDatabase

# Object lifecycle. "stale": the bank on disk was built with another feature model.
QUEUED, RENDERING, EMBEDDING, READY, FAILED, STALE = "queued", "rendering", "embedding", "ready", "failed", "stale"
IN_PROGRESS = (QUEUED, RENDERING, EMBEDDING)
OBJECT_STATUSES = (QUEUED, RENDERING, EMBEDDING, READY, FAILED, STALE)
JOB_DONE, JOB_CANCELLED = "done", "cancelled"
INTERRUPTED_REASON = "interrupted by restart"


@dataclass(frozen=True)
class BuildJob:
    """What a build needs of its job: the ids, and the object's name, mesh format and template set."""

    job_id: str
    object_id: str
    name: str
    mesh_ext: str
    units: str | None
    views: str
    inplane_step_deg: float


@dataclass(frozen=True)
class ObjectRecord:
    id: str
    name: str
    status: str
    reason: str | None
    progress: float
    mesh_ext: str
    units: str | None
    views: str
    inplane_step_deg: float
    template_count: int
    model_hash: str | None
    created_at: float
    updated_at: float
    job_id: str | None  # the object's latest job
    mesh_info: str | None = None  # JSON: what the service understood of the mesh (``Mesh.info``)
    warnings: str | None = None  # JSON list of strings (``Mesh.warnings``)


@dataclass(frozen=True)
class JobRecord:
    id: str
    object_id: str
    status: str
    reason: str | None
    progress: float
    created_at: float
    started_at: float | None
    finished_at: float | None


_OBJECT_SELECT = """
SELECT o.*, (SELECT j.id FROM jobs j WHERE j.object_id = o.id ORDER BY j.created_at DESC LIMIT 1) AS job_id
FROM objects o
"""


class Repository:
    """Over SQLite (``db.Database``, one box) or PostgreSQL (``postgres.PostgresDatabase``, replicas): the SQL
    below is what both understand. Every change to an object also sends a change notice (``<status>:<id>``,
    ``deleted:<id>``) that the replicas' listeners receive once the transaction commits."""

    def __init__(self, db: SqlDatabase):
        self.db = db

    # --- objects
    def create_object(self, *, object_id: str, job_id: str, name: str, mesh_ext: str, units: str | None,
                      views: str, inplane_step_deg: float, mesh_info: dict | None = None,
                      warnings: list[str] | None = None) -> ObjectRecord:
        """Insert an object and its queued build job in one transaction."""
        now = time.time()
        with self.db.transaction() as conn:
            conn.execute(
                "INSERT INTO objects (id, name, status, progress, mesh_ext, units, views, inplane_step_deg,"
                " created_at, updated_at, mesh_info, warnings) VALUES (?, ?, ?, 0, ?, ?, ?, ?, ?, ?, ?, ?)",
                (object_id, name, QUEUED, mesh_ext, units, views, inplane_step_deg, now, now,
                 None if mesh_info is None else json.dumps(mesh_info), json.dumps(warnings or [])),
            )
            conn.execute(
                "INSERT INTO jobs (id, object_id, status, progress, created_at) VALUES (?, ?, ?, 0, ?)",
                (job_id, object_id, QUEUED, now),
            )
            self.db.notify(conn, f"{QUEUED}:{object_id}")
        record = self.get_object(object_id=object_id)
        assert record is not None  # just inserted, in the same connection
        return record

    def get_object(self, *, object_id: str) -> ObjectRecord | None:
        rows = self.db.query(_OBJECT_SELECT + " WHERE o.id = ?", (object_id,))
        return ObjectRecord(**dict(rows[0])) if rows else None

    def list_objects(self, *, status: str | None = None) -> list[ObjectRecord]:
        if status is None:
            rows = self.db.query(_OBJECT_SELECT + " ORDER BY o.created_at, o.id")
        else:
            rows = self.db.query(_OBJECT_SELECT + " WHERE o.status = ? ORDER BY o.created_at, o.id", (status,))
        return [ObjectRecord(**dict(row)) for row in rows]

    def set_object_status(self, *, object_id: str, status: str, reason: str | None = None,
                          progress: float | None = None, template_count: int | None = None,
                          model_hash: str | None = None) -> None:
        """Update an object and its latest job together so the two never disagree."""
        if status not in OBJECT_STATUSES:
            raise ValueError(f"unknown object status {status!r}")
        now = time.time()
        job_status = {READY: JOB_DONE, STALE: JOB_DONE}.get(status, status)
        finished = now if status in (READY, FAILED) else None
        with self.db.transaction() as conn:
            conn.execute(
                "UPDATE objects SET status = ?, reason = ?, progress = COALESCE(?, progress),"
                " template_count = COALESCE(?, template_count), model_hash = COALESCE(?, model_hash),"
                " updated_at = ? WHERE id = ?",
                (status, reason, progress, template_count, model_hash, now, object_id),
            )
            if status != STALE:  # staleness is found at start-up, long after the job finished
                conn.execute(
                    "UPDATE jobs SET status = ?, reason = ?, progress = COALESCE(?, progress),"
                    " started_at = COALESCE(started_at, CASE WHEN ? IN ('rendering', 'embedding') THEN ? END),"
                    " finished_at = COALESCE(?, finished_at)"
                    " WHERE id = (SELECT id FROM jobs WHERE object_id = ? ORDER BY created_at DESC LIMIT 1)",
                    (job_status, reason, progress, status, now, finished, object_id),
                )
            if status not in IN_PROGRESS:  # what replicas serve changes only when a build ends
                self.db.notify(conn, f"{status}:{object_id}")

    def set_progress(self, *, object_id: str, progress: float) -> None:
        with self.db.transaction() as conn:
            conn.execute("UPDATE objects SET progress = ?, updated_at = ? WHERE id = ?",
                         (progress, time.time(), object_id))
            conn.execute("UPDATE jobs SET progress = ? WHERE object_id = ? AND finished_at IS NULL",
                         (progress, object_id))

    def delete_object(self, *, object_id: str) -> bool:
        with self.db.transaction() as conn:
            cursor = conn.execute("DELETE FROM objects WHERE id = ?", (object_id,))
            self.db.notify(conn, f"deleted:{object_id}")
        return cursor.rowcount > 0

    def fail_interrupted(self) -> list[str]:
        """Mark every object whose build was cut short by a crash/restart as failed; returns their ids.

        We fail rather than re-queue: a mesh that crashed the process would otherwise crash it again at
        every start-up, and the client can simply register it again.
        """
        ids = [r.id for r in self.list_objects() if r.status in IN_PROGRESS]
        for object_id in ids:
            self.set_object_status(object_id=object_id, status=FAILED, reason=INTERRUPTED_REASON)
        return ids

    # --- jobs
    def get_job(self, *, job_id: str) -> JobRecord | None:
        rows = self.db.query("SELECT id, object_id, status, reason, progress, created_at, started_at, finished_at"
                             " FROM jobs WHERE id = ?", (job_id,))
        return JobRecord(**dict(rows[0])) if rows else None

    def count_by_status(self) -> dict[str, int]:
        rows = self.db.query("SELECT status, COUNT(*) AS n FROM objects GROUP BY status")
        return {row["status"]: row["n"] for row in rows}
