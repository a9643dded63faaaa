"""One running service: open the store, load the model, preload every ready object's bank, report
readiness and metrics, and close. It builds the two use-case services the routes call: ``objects``
(``ObjectService``) and ``poses`` (``PoseService``)."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from service.config import Settings
from service.errors import BankMismatch
from service.metrics import Metrics
from service.schemas import ModelInfo
from service.schemas import Readiness as ReadinessBody
from service.store import repository as status
from service.store.db import Database
from service.store.files import DataLayout
from service.store.repository import Repository
from service.usecases.objects import ObjectService
from service.usecases.pose import PoseService

if TYPE_CHECKING:
    from service.pipeline import PoseEngine

log = logging.getLogger(__name__)


@dataclass
class Readiness:
    ready: bool = False
    reason: str | None = "loading template banks"
    loaded: int = 0
    failed: int = 0
    done: threading.Event = field(default_factory=threading.Event)


class Runtime:
    """Everything one running service holds. ``start()`` must run before ``objects`` and ``poses`` exist."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.layout = DataLayout(settings.data_dir)
        self.metrics = Metrics()
        self.readiness = Readiness()
        self.db: Database | None = None
        self.repository: Repository | None = None
        self.engine: PoseEngine | None = None  # once start() ran
        self.objects: ObjectService | None = None
        self.poses: PoseService | None = None
        self._loader: threading.Thread | None = None

    @property
    def jobs(self):
        """The build queue (``ObjectService.jobs``), None before start()."""
        return None if self.objects is None else self.objects.jobs

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, preload_in_background: bool = True) -> None:
        """Open the store, load the feature model (a broken model fails start-up loudly), then load every
        ready object's bank — in a background thread so /healthz answers at once; /readyz waits for it."""
        from service.inference.onnx_model import FeatureModel
        from service.pipeline import PoseEngine

        self.layout.ensure()
        self.db = Database(self.layout.db_path)
        self.repository = Repository(self.db)
        interrupted = self.repository.fail_interrupted()
        if interrupted:
            log.warning("marked %d interrupted build(s) failed: %s", len(interrupted), ", ".join(interrupted))
        model = FeatureModel.load(Path(self.settings.model), intra_threads=self.settings.ort_intra_threads,
                                   inter_threads=self.settings.ort_inter_threads)
        self.engine = engine = PoseEngine(model, self.settings)
        log.info("feature model %s (%s) loaded from %s", engine.model_info["name"], engine.model_info["hash"][:12],
                 self.settings.model)
        self.objects = ObjectService(settings=self.settings, layout=self.layout, repository=self.repository,
                                     engine=self.engine, on_change=self.refresh_gauges)
        self.poses = PoseService(settings=self.settings, engine=self.engine, repository=self.repository,
                                 metrics=self.metrics,
                                 is_ready=lambda: (self.readiness.ready, self.readiness.reason))
        self.objects.start()
        if preload_in_background:
            self._loader = threading.Thread(target=self._preload_banks, name="posebank-preload", daemon=True)
            self._loader.start()
        else:
            self._preload_banks()

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join(timeout=60)
        if self.objects is not None:
            self.objects.close()
        if self.db is not None:
            self.db.close()

    def _preload_banks(self) -> None:
        from service.engine.bank import load_bank

        engine, repository = self.engine, self.repository
        assert engine is not None and repository is not None, "start() opens the store and the engine first"
        expected_hash = engine.model_info["hash"]
        loaded = failed = 0
        try:
            # Stale objects are retried too: the model they were built with may be back.
            for record in repository.list_objects(status=status.READY) + \
                    repository.list_objects(status=status.STALE):
                try:
                    bank = load_bank(self.layout.bank_path(record.id), expected_hash)
                except BankMismatch as exc:
                    log.warning("object %s (%s) is stale: %s", record.id, record.name, exc.message)
                    repository.set_object_status(
                        object_id=record.id, status=status.STALE,
                        reason=f"template bank was built with another feature model; register the mesh "
                               f"again to rebuild it ({exc.message})")
                    failed += 1
                    continue
                except Exception as exc:  # missing or corrupt file: fail that object, never start-up
                    log.error("object %s (%s): cannot load its bank: %s", record.id, record.name, exc)
                    repository.set_object_status(object_id=record.id, status=status.FAILED,
                                                      reason=f"template bank unreadable: {exc}")
                    failed += 1
                    continue
                engine.add_bank(record.id, record.name, bank)
                if record.status != status.READY:
                    repository.set_object_status(object_id=record.id, status=status.READY,
                                                      progress=1.0, template_count=len(bank))
                loaded += 1
            self.readiness.ready, self.readiness.reason = True, None
            log.info("ready: %d object bank(s) loaded, %d not servable", loaded, failed)
        except Exception as exc:
            log.exception("preloading banks failed")
            self.readiness.reason = f"preloading banks failed: {exc}"
        finally:
            self.readiness.loaded, self.readiness.failed = loaded, failed
            self.readiness.done.set()
            self.refresh_gauges()

    # ------------------------------------------------------------------ readiness and metrics
    def readiness_report(self) -> ReadinessBody:
        model = None if self.engine is None else ModelInfo(**self.engine.model_info)
        return ReadinessBody(ready=self.readiness.ready, objects_loaded=self.readiness.loaded,
                             objects_failed=self.readiness.failed, model=model, reason=self.readiness.reason)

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
                self.metrics.set_object_counts(self.repository.count_by_status(), status.OBJECT_STATUSES)
            if self.engine is not None:
                self.metrics.templates.set(int(self.engine.template_count))
            self.metrics.ready.set(1 if self.readiness.ready else 0)
            if self.poses is not None:
                self.metrics.pose_in_flight.set(self.poses.admission.in_flight)
        except Exception:  # metrics must never break a request or a job
            log.debug("gauge refresh failed", exc_info=True)
