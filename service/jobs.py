"""Object builds (render → embed → save → serve) on ONE background worker thread with a bounded queue.

One thread because rendering owns a GL context and embedding already uses every core through ONNX
Runtime; a second concurrent build would only make both slower. The queue is bounded so a burst of
registrations is refused (503 + Retry-After) instead of piling up unbounded work.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from service.errors import QueueFull
from service.store import repository as repo_status
from service.store.files import DataLayout
from service.store.repository import Repository

log = logging.getLogger(__name__)

# Share of the progress bar per stage. PoseEngine.build_bank renders views a chunk ahead of the embedding,
# so "rendering" lasts only until the first chunk is rendered, and the embedding sets the pace after that.
_STAGE_SPAN = {"rendering": (0.0, 0.05), "embedding": (0.05, 0.98)}
_PROGRESS_WRITE_EVERY = 0.02


@dataclass(frozen=True)
class BuildJob:
    job_id: str
    object_id: str
    name: str
    mesh_ext: str
    units: str | None
    views: str
    inplane_step_deg: float


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (Linux schedules threads one by one; threads it starts
    later inherit the value). Elsewhere, or where refused, builds keep the normal priority."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        thread_id = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, thread_id, os.getpriority(os.PRIO_PROCESS, thread_id) + nice)
    except OSError as exc:
        log.warning("build worker keeps its priority: %s", exc)


class JobCancelled(Exception):
    """Raised from the progress callback to abandon a build whose object was deleted."""


# build(job, progress) → bank; commit(job, bank) saves it, marks it ready and serves it (serving last). Injected by the runtime so
# this module knows only about queueing, cancellation and status bookkeeping.
BuildFn = Callable[[BuildJob, Callable[[str, float], None]], Any]
CommitFn = Callable[[BuildJob, Any], int]


class JobRunner:
    def __init__(self, *, repository: Repository, layout: DataLayout, build: BuildFn, commit: CommitFn,
                 queue_size: int, on_change: Callable[[], None] | None = None, nice: int = 0):
        self.repository = repository
        self._nice = nice
        self.layout = layout
        self._build = build
        self._commit = commit
        self._queue: queue.Queue[BuildJob | None] = queue.Queue(maxsize=queue_size)
        self._cancelled: set[str] = set()
        self._on_change = on_change or (lambda: None)
        # Held while a finished build is written and served, and by DELETE, so a delete never races a
        # half-written object directory.
        self.commit_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._current: str | None = None
        self._idle = threading.Event()
        self._idle.set()

    # --- lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="posebank-build", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Ask the worker to finish; a build in progress is abandoned (its object is marked failed at the
        next start-up as interrupted, like a crash)."""
        if self._thread is None:
            return
        if self._current is not None:
            self._cancelled.add(self._current)
        while True:  # drop waiting jobs; they stay 'queued' in the database → failed as interrupted
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._queue.put(None)
        self._thread.join(timeout)
        self._thread = None

    @property
    def depth(self) -> int:
        return self._queue.qsize()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """For tests and the CLI: block until nothing is queued or running."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._queue.unfinished_tasks == 0:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.05)

    # --- API side
    def submit(self, job: BuildJob) -> None:
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            raise QueueFull(f"the build queue is full ({self._queue.maxsize} jobs); retry later") from None
        self._on_change()

    def cancel(self, object_id: str) -> None:
        """A queued job is skipped when dequeued; a running one stops at its next progress report."""
        self._cancelled.add(object_id)

    # --- worker side
    def _run(self) -> None:
        lower_thread_priority(self._nice)
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                self._current = job.object_id
                self._on_change()
                self._run_one(job)
            except Exception:  # never let one job kill the worker
                log.exception("build worker: unexpected error")
            finally:
                self._current = None
                self._queue.task_done()
                self._on_change()

    def _is_cancelled(self, object_id: str) -> bool:
        return object_id in self._cancelled

    def _run_one(self, job: BuildJob) -> None:
        if self._is_cancelled(job.object_id):
            self._cancelled.discard(job.object_id)
            return
        started = time.monotonic()
        last: dict[str, Any] = {"stage": None, "progress": -1.0}

        def progress(stage: str, fraction: float) -> None:
            if self._is_cancelled(job.object_id):
                raise JobCancelled(job.object_id)
            low, high = _STAGE_SPAN.get(stage, (0.0, 0.98))
            overall = low + (high - low) * min(max(float(fraction), 0.0), 1.0)
            if stage != last["stage"]:
                self.repository.set_object_status(object_id=job.object_id, status=stage, progress=overall)
            elif overall - last["progress"] >= _PROGRESS_WRITE_EVERY:
                self.repository.set_progress(object_id=job.object_id, progress=overall)
            else:
                return
            last["stage"], last["progress"] = stage, overall

        try:
            progress("rendering", 0.0)
            bank = self._build(job, progress)
            with self.commit_lock:
                if self._is_cancelled(job.object_id):
                    raise JobCancelled(job.object_id)
                template_count = self._commit(job, bank)  # saves, marks ready, serves
            log.info("object %s (%s) ready: %d templates in %.1f s", job.object_id, job.name, template_count,
                     time.monotonic() - started)
        except JobCancelled:
            log.info("object %s: build abandoned (deleted or shutting down)", job.object_id)
        except Exception as exc:
            reason = getattr(exc, "message", None) or f"{type(exc).__name__}: {exc}"
            log.warning("object %s (%s) failed: %s", job.object_id, job.name, reason,
                        exc_info=not hasattr(exc, "code"))
            with self.commit_lock:
                if not self._is_cancelled(job.object_id):
                    self.repository.set_object_status(object_id=job.object_id, status=repo_status.FAILED,
                                                      reason=reason)
        finally:
            self._cancelled.discard(job.object_id)
