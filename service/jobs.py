"""Object builds (render → embed → save → serve) on ONE background worker thread with a bounded queue.

One thread because rendering owns a GL context and embedding already uses every core through ONNX
Runtime; a second concurrent build would only make both slower. The queue is bounded so a burst of
registrations is refused (503 + Retry-After) instead of piling up unbounded work.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from service.errors import QueueFull, StoreUnavailable
from service.store import repository as repo_status
from service.store.files import DataLayout
from service.store.repository import BuildJob, Repository
from service.threads import lower_thread_priority

log = logging.getLogger(__name__)

# Share of the progress bar per stage. PoseEngine.build_bank renders views a chunk ahead of the embedding,
# so "rendering" lasts only until the first chunk is rendered, and the embedding sets the pace after that.
_STAGE_SPAN = {"rendering": (0.0, 0.05), "embedding": (0.05, 0.98)}
_PROGRESS_WRITE_EVERY = 0.02


class JobCancelled(Exception):
    """Raised from the progress callback to abandon a build whose object was deleted."""


# build(job, progress) → bank; commit(job, bank) saves it, marks it ready and serves it (serving last). Injected by the runtime so
# this module knows only about queueing, cancellation and status bookkeeping.
BuildFn = Callable[[BuildJob, Callable[[str, float], None]], Any]
CommitFn = Callable[[BuildJob, Any], int]


class JobRunner:
    claims_again_after_outages = False  # one box: nothing else would ever pick a job up again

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

    def wake(self) -> None:
        """For a change notice of a new job: this queue's worker is woken by ``submit`` itself."""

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
            with self._finishing(job):
                template_count = self._commit(job, bank)  # saves, marks ready, serves
            self._committed(job)
            log.info("object %s (%s) ready: %d templates in %.1f s", job.object_id, job.name, template_count,
                     time.monotonic() - started)
        except JobCancelled:
            log.info("object %s: build abandoned (deleted, shutting down or taken over)", job.object_id)
        except Exception as exc:
            if isinstance(exc, StoreUnavailable) and self.claims_again_after_outages:
                # Replicas: an outage of the database or the bank store is not the mesh's fault, so the job is
                # not failed; its lease runs out and it is claimed again (an attempt spent).
                log.warning("object %s: build cut short, to be claimed again once its lease expires: %s",
                            job.object_id, exc.message)
                return
            reason = getattr(exc, "message", None) or f"{type(exc).__name__}: {exc}"
            log.warning("object %s (%s) failed: %s", job.object_id, job.name, reason,
                        exc_info=not hasattr(exc, "code"))
            try:
                with self._finishing(job):
                    self.repository.set_object_status(object_id=job.object_id, status=repo_status.FAILED,
                                                      reason=reason)
            except JobCancelled:
                pass
        finally:
            self._cancelled.discard(job.object_id)

    @contextmanager
    def _finishing(self, job: BuildJob) -> Iterator[None]:
        """Held while a build's outcome is written: the commit lock, and the job still wanted (else
        ``JobCancelled``)."""
        with self.commit_lock:
            if self._is_cancelled(job.object_id):
                raise JobCancelled(job.object_id)
            yield

    def _committed(self, job: BuildJob) -> None:
        """After a build's commit: nothing more on one box (commit already serves the bank)."""


class SharedJobRunner(JobRunner):
    """The build worker of one replica among several: jobs come from the ``jobs`` table in PostgreSQL
    (``postgres.SharedBuildQueue``), claimed with a lease that a heartbeat thread renews while the build runs.

    A replica that dies stops renewing; once the lease expires another replica claims the job and builds it
    from the start. A worker that finds its lease gone (the object deleted, or the job taken over after a stall)
    abandons its build, and commits only while it holds the job's row, so a job is finished once. After a commit
    ``on_committed`` runs, which loads the new bank here; the other replicas load it on the change notice.
    """

    claims_again_after_outages = True

    def __init__(self, *, queue, worker_id: str, on_committed: Callable[[str], None], poll_s: float = 1.0,
                 **kwargs):
        super().__init__(**kwargs)
        self.queue = queue  # postgres.SharedBuildQueue
        self.worker_id = worker_id
        self._on_committed = on_committed
        self._poll_s = poll_s
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._lost: set[str] = set()
        self._finished: set[str] = set()

    def start(self) -> None:
        log.info("build worker %s takes jobs from the shared queue", self.worker_id)
        super().start()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming; a build in progress is abandoned and its job handed back at once."""
        if self._thread is None:
            return
        self._stopping.set()
        if self._current is not None:
            self._cancelled.add(self._current)
        self._wake.set()
        self._thread.join(timeout)
        self._thread = None

    @property
    def depth(self) -> int:
        return self.queue.waiting()

    def wait_idle(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._current is not None or self.depth:
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def submit(self, job: BuildJob) -> None:
        """The job's row is already queued (``Repository.create_object``); wake this replica's worker."""
        self.wake()
        self._on_change()

    def wake(self) -> None:
        self._wake.set()

    def _is_cancelled(self, object_id: str) -> bool:
        return object_id in self._cancelled or object_id in self._lost

    def _run(self) -> None:
        lower_thread_priority(self._nice)
        while not self._stopping.is_set():
            try:
                claim = self.queue.claim(self.worker_id)
            except StoreUnavailable as exc:
                log.warning("build worker: %s", exc.message)
                claim = None
            except Exception:
                log.exception("build worker: claiming a job failed; retrying")
                claim = None
            if claim is None:
                self._wake.wait(self._poll_s)
                self._wake.clear()
                continue
            job = claim  # a Claim is the BuildJob it leases
            self._current = job.object_id
            beating = threading.Event()
            heartbeat = threading.Thread(target=self._heartbeat, args=(job, beating), name="posebank-lease",
                                         daemon=True)
            heartbeat.start()
            self._on_change()
            try:
                self._run_one(job)
            except Exception:  # never let one job kill the worker
                log.exception("build worker: unexpected error")
            finally:
                beating.set()
                heartbeat.join()
                if self._stopping.is_set():
                    self._release(job)
                self._lost.discard(job.object_id)
                self._finished.discard(job.object_id)
                self._current = None
                self._on_change()

    def _release(self, job: BuildJob) -> None:
        try:
            self.queue.release(job.job_id, self.worker_id)
        except Exception:  # it will expire instead
            log.warning("could not hand job %s back; its lease will expire", job.job_id, exc_info=True)

    def _heartbeat(self, job: BuildJob, done: threading.Event) -> None:
        while not done.wait(self.queue.lease_s / 3):
            if job.object_id in self._finished:
                return
            try:
                held = self.queue.renew(job.job_id, self.worker_id)
            except Exception:
                log.warning("renewing the lease of job %s failed; retrying", job.job_id, exc_info=True)
                continue
            if not held:
                log.warning("object %s: lease lost (deleted or taken over); abandoning its build", job.object_id)
                self._lost.add(job.object_id)
                return

    @contextmanager
    def _finishing(self, job: BuildJob) -> Iterator[None]:
        from service.store.postgres import LeaseLost

        with self.commit_lock:
            if self._is_cancelled(job.object_id):
                raise JobCancelled(job.object_id)
            try:
                with self.queue.holding(job.job_id, self.worker_id):
                    yield
            except LeaseLost:
                raise JobCancelled(job.object_id) from None
            self._finished.add(job.object_id)  # the job is closed: its heartbeat has nothing left to renew

    def _committed(self, job: BuildJob) -> None:
        self._on_committed(job.object_id)
