"""One running service: open the store, load the model, preload every ready object's bank, report
readiness and metrics, and close. It builds the two use-case services the routes call: ``objects``
(``ObjectService``) and ``poses`` (``PoseService``)."""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from service.config import Settings
from service.engine.render.renderer import RENDERER_VERSION
from service.errors import BankMismatch, BankStoreUnavailable, ObjectNotFound
from service.metrics import Metrics
from service.store.blobs import FolderStore, S3Store, open_store
from service.store.db import Database
from service.store.files import DataLayout, is_object_id
from service.store.repository import FAILED, OBJECT_STATUSES, QUEUED, READY, STALE, Repository
from service.usecases.objects import ObjectService
from service.usecases.pose import PoseService

if TYPE_CHECKING:
    from service.pipeline import PoseEngine
    from service.store.postgres import ChangeListener, PostgresDatabase

log = logging.getLogger(__name__)
PRELOAD_BATCH = 32  # banks added to the engine at once while loading many (one index rebuild each batch)


def _warn_if_rendered_before(object_id: str, name: str, bank) -> None:
    """Log banks whose templates an older renderer made (``RENDERER_VERSION``): they are served as they are, as
    their descriptors match the model; registering the mesh again renders them anew."""
    version = int(bank.meta.get("renderer_version", 1))  # banks from before the field: version 1
    if version < RENDERER_VERSION:
        log.warning("object %s (%s): templates rendered by an older renderer (version %s, now %s); register the "
                    "mesh again for templates in its stored colours", object_id, name, version, RENDERER_VERSION)


@dataclass
class Readiness:
    ready: bool = False
    reason: str | None = "loading template banks"
    loaded: int = 0
    failed: int = 0
    done: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class ReadinessReport:
    """What /readyz says (``api`` turns it into the body): whether the model and every ready object's bank are
    loaded, how many loaded and failed, the model (name, hash), why not ready, and the ONNX Runtime providers the
    model runs on."""

    ready: bool
    objects_loaded: int
    objects_failed: int
    model: dict[str, str] | None
    reason: str | None
    ort_providers: list[str] | None


class Runtime:
    """Everything one running service holds. ``start()`` must run before ``objects`` and ``poses`` exist."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.layout = DataLayout(settings.data_dir)
        self.bank_store: FolderStore | S3Store = FolderStore()  # start() opens the one the settings name
        self.metrics = Metrics()
        self.readiness = Readiness()
        self.db: Database | PostgresDatabase | None = None
        self.repository: Repository | None = None
        self.engine: PoseEngine | None = None  # once start() ran
        self.objects: ObjectService | None = None
        self.poses: PoseService | None = None
        self._loader: threading.Thread | None = None
        self._listener: ChangeListener | None = None  # replicas only
        self._sync_lock = threading.Lock()
        # Replicas: ready objects whose bank would not load, by the updated_at they were tried at (not retried
        # at every resync until the object changes).
        self._unservable: dict[str, float] = {}

    @property
    def jobs(self):
        """The build queue (``ObjectService.jobs``), None before start()."""
        return None if self.objects is None else self.objects.jobs

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, preload_in_background: bool = True) -> None:
        """Open the store, load the feature model (a broken model fails start-up loudly), then load every
        ready object's bank — in a background thread so /healthz answers at once; /readyz waits for it."""
        from service.engine.config import EngineConfig
        from service.inference.onnx_model import FeatureModel
        from service.pipeline import PoseEngine

        self.layout.ensure()
        shared_queue, worker_id = None, None
        if self.settings.database_url is None:
            self.db = Database(self.layout.db_path)
            self.repository = Repository(self.db)
            interrupted = self.repository.fail_interrupted()
            if interrupted:
                log.warning("marked %d interrupted build(s) failed: %s", len(interrupted), ", ".join(interrupted))
        else:
            # Replicas: another one may be building right now, so nothing is failed here; a build whose replica
            # died is taken over when its lease expires (postgres.SharedBuildQueue).
            from service.store.postgres import PostgresDatabase, SharedBuildQueue

            self.db = PostgresDatabase(self.settings.database_url.get_secret_value(),
                                       pool_size=self.settings.database_pool_size)
            self.repository = Repository(self.db)
            shared_queue = SharedBuildQueue(self.db, self.repository, lease_s=self.settings.build_lease_s,
                                            max_attempts=self.settings.build_max_attempts)
            worker_id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"  # names its leases
            self.bank_store = open_store(self.settings, self.layout)
            self.bank_store.check()  # an unreachable bank store fails start-up, as an unreachable database does
            if isinstance(self.bank_store, S3Store):
                log.info("replica mode: objects and the build queue in PostgreSQL, banks in %s (cached in %s)",
                         self.bank_store.url, self.layout.data_dir)
            else:
                log.info("replica mode: objects and the build queue in PostgreSQL, banks in %s",
                         self.layout.data_dir)
        model = FeatureModel.load(Path(self.settings.model), intra_threads=self.settings.ort_intra_threads,
                                   inter_threads=self.settings.ort_inter_threads, providers=self.settings.ort_providers,
                                   providers_required=self.settings.ort_providers_required)
        log.info("ONNX Runtime providers: %s", ", ".join(model.providers))
        for provider in model.providers:
            self.metrics.ort_provider.labels(provider=provider).set(1)
        # the refinement renders each object's stored mesh, read through the object service made below
        self.engine = engine = PoseEngine(
            model, EngineConfig.from_settings(self.settings),
            mesh_source=lambda object_id: None if self.objects is None else self.objects.render_mesh(object_id))
        log.info("feature model %s (%s) loaded from %s", engine.model_info["name"], engine.model_info["hash"][:12],
                 self.settings.model)
        self.objects = ObjectService(settings=self.settings, layout=self.layout, repository=self.repository,
                                     engine=self.engine, on_change=self.refresh_gauges, shared_queue=shared_queue,
                                     worker_id=worker_id,
                                     on_committed=self._serve_committed,
                                     bank_store=self.bank_store)
        self.poses = PoseService(settings=self.settings, engine=self.engine, repository=self.repository,
                                 metrics=self.metrics,
                                 is_ready=lambda: (self.readiness.ready, self.readiness.reason))
        self.objects.start()
        preload = self._preload_banks if shared_queue is None else self._preload_shared
        if preload_in_background:
            self._loader = threading.Thread(target=preload, name="posebank-preload", daemon=True)
            self._loader.start()
        else:
            preload()

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join(timeout=60)
        if self._listener is not None:
            self._listener.stop()
        if self.objects is not None:
            self.objects.close()
        if self.engine is not None:
            self.engine.close()
        if self.db is not None:
            self.db.close()

    def _preload_banks(self) -> None:
        from service.engine.match.bank import load_bank

        engine, repository = self.engine, self.repository
        assert engine is not None and repository is not None, "start() opens the store and the engine first"
        expected_hash = engine.model_info["hash"]
        loaded = failed = 0
        pending: list = []  # added in batches: each addition rebuilds the engine's index

        def serve_pending() -> None:
            engine.add_banks([(record.id, record.name, bank) for record, bank in pending])
            for record, bank in pending:
                if record.status != READY:
                    repository.set_object_status(object_id=record.id, status=READY,
                                                 progress=1.0, template_count=len(bank))
            pending.clear()

        try:
            # Stale objects are retried too: the model they were built with may be back.
            for record in repository.list_objects(status=READY) + \
                    repository.list_objects(status=STALE):
                try:
                    bank = load_bank(self.layout.bank_path(record.id), expected_hash, mmap=self.settings.bank_mmap)
                except BankMismatch as exc:
                    log.warning("object %s (%s) is stale: %s", record.id, record.name, exc.message)
                    repository.set_object_status(
                        object_id=record.id, status=STALE,
                        reason=f"template bank was built with another feature model; register the mesh "
                               f"again to rebuild it ({exc.message})")
                    failed += 1
                    continue
                except Exception as exc:  # missing or corrupt file: fail that object, never start-up
                    log.error("object %s (%s): cannot load its bank: %s", record.id, record.name, exc)
                    repository.set_object_status(object_id=record.id, status=FAILED,
                                                      reason=f"template bank unreadable: {exc}")
                    failed += 1
                    continue
                _warn_if_rendered_before(record.id, record.name, bank)
                pending.append((record, bank))
                loaded += 1
                if len(pending) == PRELOAD_BATCH:
                    serve_pending()
            serve_pending()
            self.readiness.ready, self.readiness.reason = True, None
            log.info("ready: %d object bank(s) loaded, %d not servable", loaded, failed)
        except Exception as exc:
            log.exception("preloading banks failed")
            self.readiness.reason = f"preloading banks failed: {exc}"
        finally:
            self.readiness.loaded, self.readiness.failed = loaded, failed
            self.readiness.done.set()
            self.refresh_gauges()

    # ------------------------------------------------------------------ replicas
    def _preload_shared(self) -> None:
        """Replicas: serve what the database says is ready, then follow its change notices."""
        from service.store.postgres import ChangeListener, PostgresDatabase

        assert isinstance(self.db, PostgresDatabase)
        try:
            self.sync_served()
            log.info("ready: %d object bank(s) loaded, %d not servable", self.readiness.loaded,
                     self.readiness.failed)
        except Exception as exc:  # not ready until a later sync (a notice or the resync) succeeds
            log.exception("preloading banks failed")
            self.readiness.reason = f"preloading banks failed: {exc}"
        finally:
            self.readiness.done.set()
        self._listener = ChangeListener(self.db, self._on_notice, resync_s=self.settings.sync_interval_s)
        self._listener.start()

    def _serve_committed(self, object_id: str) -> None:
        """Replicas: after this replica's build of ``object_id`` committed, serve it (and whatever else is due)."""
        try:
            self.sync_served()
        except BankStoreUnavailable as exc:  # another object's bank; this one's is local
            log.warning("serving after the build of %s: %s (retried at the next sync)", object_id, exc.message)

    def _on_notice(self, payload: str | None) -> None:
        """A change notice (``<status>:<id>``, ``deleted:<id>``), or None for a periodic resync."""
        if payload is not None and payload.startswith(f"{QUEUED}:"):
            if self.objects is not None:
                self.objects.jobs.wake()
            return
        try:
            self.sync_served()
        finally:
            if payload is not None and payload.startswith("deleted:"):
                # Also an object this replica cached but never served (a mesh fetched for a failed build), and
                # even if the sync met an outage.
                with self._sync_lock:  # not while a sync may be downloading into the folder
                    self._drop_cached(payload.removeprefix("deleted:"))

    def _drop_cached(self, object_id: str) -> None:
        """S3 bank store: remove a deleted object's files from this replica's cache (the folder store is shared:
        only the DELETE removes files there). The caller holds ``_sync_lock``."""
        if self.bank_store.is_cache and is_object_id(object_id):
            self.layout.remove_object(object_id)

    def sync_served(self) -> None:
        """Replicas: serve exactly the objects the database marks ready, loading banks from the shared folder
        (S3 bank store: from the local cache, downloading those not in it); ready once that is done.

        A bank is saved (and published) atomically and its object marked ready only after, so a bank named by a
        ready object is complete. One that will not load (another model, an unreadable file, absent from the
        store) is logged and left unserved here; its status is left alone, as other replicas may serve it. A
        bank store outage stops the sync after serving what loaded, and raises ``BankStoreUnavailable``: the
        next sync (a notice or the resync) tries the rest again."""
        from service.engine.match.bank import load_bank

        engine, repository = self.engine, self.repository
        assert engine is not None and repository is not None
        with self._sync_lock:
            ready = {record.id: record for record in repository.list_objects(status=READY)}
            served = set(engine.object_ids)
            for object_id in served - ready.keys():
                try:
                    engine.remove(object_id)
                except ObjectNotFound:  # removed meanwhile by a DELETE on this replica
                    continue
                log.info("object %s: no longer served (deleted, or no longer ready)", object_id)
                if self.bank_store.is_cache and repository.get_object(object_id=object_id) is None:
                    self._drop_cached(object_id)  # deleted: its deleted notice may have been missed
            self._unservable = {k: v for k, v in self._unservable.items() if k in ready}
            unservable = 0
            pending: list = []
            outage: BankStoreUnavailable | None = None
            for object_id in sorted(ready.keys() - served):
                record = ready[object_id]
                if self._unservable.get(object_id) == record.updated_at:
                    unservable += 1
                    continue
                bank_path = self.layout.bank_path(object_id)
                try:
                    if not self.bank_store.fetch(bank_path):
                        raise FileNotFoundError(f"{bank_path} is in neither this replica's folder nor the bank store")
                    bank = load_bank(bank_path, engine.model_info["hash"], mmap=self.settings.bank_mmap)
                except BankStoreUnavailable as exc:  # not the bank's fault: retried at the next sync
                    outage = exc
                    break
                except Exception as exc:
                    log.error("object %s (%s): cannot serve its bank: %s", object_id, record.name, exc)
                    self._unservable[object_id] = record.updated_at
                    unservable += 1
                    continue
                _warn_if_rendered_before(object_id, record.name, bank)
                pending.append((object_id, record.name, bank))
                if len(pending) == PRELOAD_BATCH:
                    self._serve(pending)
            self._serve(pending)
            self.readiness.loaded, self.readiness.failed = len(engine.object_ids), unservable
            if outage is not None:
                self.refresh_gauges()
                raise outage
            self.readiness.ready, self.readiness.reason = True, None
        self.refresh_gauges()

    def _serve(self, pending: list) -> None:
        """Replicas: serve the loaded (object_id, name, bank) of ``pending`` in one index rebuild; empties it."""
        assert self.engine is not None
        self.engine.add_banks(pending)
        for object_id, name, bank in pending:
            log.info("object %s (%s): now served (%d templates)", object_id, name, len(bank))
        pending.clear()

    # ------------------------------------------------------------------ readiness and metrics
    def readiness_report(self) -> ReadinessReport:
        engine = self.engine
        return ReadinessReport(self.readiness.ready, self.readiness.loaded, self.readiness.failed,
                               None if engine is None else dict(engine.model_info), self.readiness.reason,
                               None if engine is None else engine.model.providers)

    def wait_ready(self, timeout: float | None = None) -> bool:
        self.readiness.done.wait(timeout)
        return self.readiness.ready

    def render_metrics(self) -> bytes:
        return self.metrics.render(refresh=self.refresh_gauges)

    def refresh_gauges(self) -> None:
        try:
            if self.jobs is not None:
                self.metrics.job_queue_depth.set(self.jobs.depth)
            if self.repository is not None:
                self.metrics.set_object_counts(self.repository.count_by_status(), OBJECT_STATUSES)
            if self.engine is not None:
                self.metrics.templates.set(int(self.engine.template_count))
            self.metrics.ready.set(1 if self.readiness.ready else 0)
            if self.poses is not None:
                self.metrics.pose_in_flight.set(self.poses.admission.in_flight)
        except Exception:  # metrics must never break a request or a job
            log.debug("gauge refresh failed", exc_info=True)
