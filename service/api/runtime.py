"""Everything one running service holds (settings, store, engine, build worker, metrics) and the
operations the routes call — one method per route, so routes stay: deps → one call → schema."""

from __future__ import annotations

import functools
import logging
import os
import re
import shutil
import threading
import time
import uuid
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import anyio
import anyio.to_thread
import numpy as np

from service.api import inputs
from service.api.errors import ObjectNotReady, QueueFull
from service.config import Settings
from service.engine.mesh import load_mesh
from service.engine.viewpoints import HEMISPHERES, MAX_LEVEL, count_templates
from service.errors import (
    BankMismatch,
    EmptyMesh,
    InvalidInput,
    ModelError,
    NoObjects,
    NotReady,
    ObjectNotFound,
    Overloaded,
    PayloadTooLarge,
    UnsupportedMeshFormat,
)
from service.jobs import BuildJob, JobRunner
from service.metrics import Metrics
from service.store import repository as status
from service.store.db import Database
from service.atomic import atomic_write_bytes
from service.store.files import MESH_EXTENSIONS, DataLayout, is_object_id
from service.store.repository import ObjectRecord, Repository

log = logging.getLogger(__name__)

UNITS = ("mm", "cm", "m")
# A request's viewpoint set, as openapi.yaml states it (parse_views, which also reads the settings, is laxer);
# one digit, as MAX_LEVEL is 4.
VIEWS_PATTERN = rf"^[ \t]*(?:{'|'.join(HEMISPHERES)})-0*[0-{MAX_LEVEL}][ \t]*$"
_VIEWS = re.compile(VIEWS_PATTERN.removeprefix("^").removesuffix("$"))
# A name keeps one character once stripped; stated for the ASCII white space JSON Schema engines agree on.
NAME_PATTERN = r"[^ \t\n\r\f\v]"


class PoseAdmission:
    """Counts /pose requests admitted and not yet answered; past the limit a request is refused at once
    (503 + Retry-After) instead of waiting in an unbounded queue."""

    def __init__(self, limit: int):
        self.limit = limit
        self._count = 0
        self._lock = threading.Lock()

    def try_enter(self) -> bool:
        with self._lock:
            if self._count >= self.limit:
                return False
            self._count += 1
            return True

    def leave(self) -> None:
        with self._lock:
            self._count -= 1

    @property
    def in_flight(self) -> int:
        return self._count


@dataclass
class Readiness:
    ready: bool = False
    reason: str | None = "loading template banks"
    loaded: int = 0
    failed: int = 0
    done: threading.Event = field(default_factory=threading.Event)


class Runtime:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.layout = DataLayout(settings.data_dir)
        self.metrics = Metrics()
        self.admission = PoseAdmission(settings.max_pending_pose)
        self.readiness = Readiness()
        self.db: Database | None = None
        self.repository: Repository | None = None
        self.engine = None  # service.pipeline.PoseEngine once start() ran
        self.jobs: JobRunner | None = None
        self._render_worker = None
        self._render_worker_lock = threading.Lock()
        self._builds_model = None  # made by the build thread on its first build
        self._loader: threading.Thread | None = None
        self._pose_limiter: anyio.CapacityLimiter | None = None  # made on the event loop, first /pose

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
        self.engine = PoseEngine(model, self.settings)
        log.info("feature model %s (%s) loaded from %s", self.engine.model_info["name"],
                 self.engine.model_info["hash"][:12], self.settings.model)
        self.jobs = JobRunner(repository=self.repository, layout=self.layout, build=self._build_bank,
                              commit=self._commit_bank, queue_size=self.settings.job_queue_size,
                              on_change=self._refresh_gauges, nice=self.settings.build_nice)
        self.jobs.start()
        if preload_in_background:
            self._loader = threading.Thread(target=self._preload_banks, name="posebank-preload", daemon=True)
            self._loader.start()
        else:
            self._preload_banks()

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join(timeout=60)
        if self.jobs is not None:
            self.jobs.stop()
        with self._render_worker_lock:
            if self._render_worker is not None:
                self._render_worker.close()
                self._render_worker = None
        if self.db is not None:
            self.db.close()

    def _preload_banks(self) -> None:
        from service.engine.bank import load_bank

        expected_hash = self.engine.model_info["hash"]
        loaded = failed = 0
        try:
            # Stale objects are retried too: the model they were built with may be back.
            for record in self.repository.list_objects(status=status.READY) + \
                    self.repository.list_objects(status=status.STALE):
                try:
                    bank = load_bank(self.layout.bank_path(record.id), expected_hash)
                except BankMismatch as exc:
                    log.warning("object %s (%s) is stale: %s", record.id, record.name, exc.message)
                    self.repository.set_object_status(
                        object_id=record.id, status=status.STALE,
                        reason=f"template bank was built with another feature model; register the mesh "
                               f"again to rebuild it ({exc.message})")
                    failed += 1
                    continue
                except Exception as exc:  # missing or corrupt file: fail that object, never start-up
                    log.error("object %s (%s): cannot load its bank: %s", record.id, record.name, exc)
                    self.repository.set_object_status(object_id=record.id, status=status.FAILED,
                                                      reason=f"template bank unreadable: {exc}")
                    failed += 1
                    continue
                self._serve(record.id, record.name, bank)
                if record.status != status.READY:
                    self.repository.set_object_status(object_id=record.id, status=status.READY,
                                                      progress=1.0, template_count=_template_count(bank))
                loaded += 1
            self.readiness.ready, self.readiness.reason = True, None
            log.info("ready: %d object bank(s) loaded, %d not servable", loaded, failed)
        except Exception as exc:
            log.exception("preloading banks failed")
            self.readiness.reason = f"preloading banks failed: {exc}"
        finally:
            self.readiness.loaded, self.readiness.failed = loaded, failed
            self.readiness.done.set()
            self._refresh_gauges()

    def readiness_report(self):
        from service.api.schemas import ModelInfo, Readiness as ReadinessBody

        model = None if self.engine is None else ModelInfo(**self.engine.model_info)
        return ReadinessBody(ready=self.readiness.ready, objects_loaded=self.readiness.loaded,
                             objects_failed=self.readiness.failed, model=model, reason=self.readiness.reason)

    def render_metrics(self) -> bytes:
        return self.metrics.render(refresh=self._refresh_gauges)

    def wait_ready(self, timeout: float | None = None) -> bool:
        self.readiness.done.wait(timeout)
        return self.readiness.ready

    # ------------------------------------------------------------------ objects
    def register_object(self, *, filename: str | None, stream: BinaryIO, name: str, units: str | None,
                        views: str | None, inplane_step_deg: float | None) -> ObjectRecord:
        """Validate the upload (extension, size, a quick parse), store the mesh, queue its build.

        The upload's filename is used for its extension only (checked against a whitelist)."""
        ext = Path(filename or "").suffix.lower().lstrip(".")
        if ext not in MESH_EXTENSIONS:
            raise UnsupportedMeshFormat(
                f"mesh file extension {('.' + ext) if ext else '(none)'!s} is not supported; use one of "
                f"{', '.join('.' + e for e in MESH_EXTENSIONS)}")
        data = stream.read(self.settings.max_mesh_bytes + 1)
        if len(data) > self.settings.max_mesh_bytes:
            raise PayloadTooLarge(f"mesh is {len(data)} bytes; the limit is {self.settings.max_mesh_bytes}")
        if not data:
            raise EmptyMesh("mesh file is empty")
        name = (name or "").strip()
        if not name or len(name) > 200:
            raise InvalidInput("name must be 1..200 characters")
        if units is not None and units not in UNITS:
            raise InvalidInput(f"units must be one of {UNITS}, got {units!r}")
        if views is not None and views != "" and not _VIEWS.fullmatch(views):
            raise InvalidInput(f"views must look like 'upper-2' or 'full-2' (levels 0..{MAX_LEVEL}), got {views!r}")
        views = views or self.settings.views
        step = float(self.settings.inplane_step_deg if inplane_step_deg is None else inplane_step_deg)
        templates = count_templates(views, step)
        if templates > self.settings.max_templates_per_object:
            raise InvalidInput(f"views {views} with an in-plane step of {step:g}° make {templates} templates; the "
                               f"limit is {self.settings.max_templates_per_object} (POSEBANK_MAX_TEMPLATES_PER_OBJECT)"
                               f": use fewer views or a larger step")
        if self.jobs.depth >= self.settings.job_queue_size:  # refuse before doing any work
            raise QueueFull(f"the build queue is full ({self.settings.job_queue_size} jobs); retry later")
        # Parse now so a garbage file is a 422 in this response rather than a failed job later.
        load_mesh(data, file_type=ext, units=units, max_faces=self.settings.max_faces, name=name)

        object_id, job_id = uuid.uuid4().hex, uuid.uuid4().hex
        atomic_write_bytes(self.layout.mesh_path(object_id, ext), data)
        record = self.repository.create_object(object_id=object_id, job_id=job_id, name=name, mesh_ext=ext,
                                               units=units, views=views, inplane_step_deg=step)
        try:
            self.jobs.submit(BuildJob(job_id=job_id, object_id=object_id, name=name, mesh_ext=ext, units=units,
                                      views=views, inplane_step_deg=step))
        except QueueFull:
            self.repository.delete_object(object_id=object_id)
            self.layout.remove_object(object_id)
            raise
        self._refresh_gauges()
        return record

    def get_object(self, object_id: str) -> ObjectRecord:
        record = self.repository.get_object(object_id=object_id) if is_object_id(object_id) else None
        if record is None:
            raise ObjectNotFound(f"no object with id {object_id!r}")
        return record

    def list_objects(self) -> list[ObjectRecord]:
        return self.repository.list_objects()

    def delete_object(self, object_id: str) -> None:
        """Stop serving, cancel a queued/running build, drop the row and the files."""
        record = self.get_object(object_id)
        with self.jobs.commit_lock:
            if record.status in status.IN_PROGRESS:
                self.jobs.cancel(object_id)
            if object_id in self.engine.object_ids:
                self.engine.remove(object_id)
            self.repository.delete_object(object_id=object_id)
            self.layout.remove_object(object_id)
        self._refresh_gauges()

    def template_png(self, object_id: str, index: int) -> bytes:
        """PNG of template ``index``: its view's preview crop (stored at build time), rotated by the
        template's in-plane angle. The engine keeps previews only for in-plane 0, so for other angles the
        framing is the rotated preview's, not the exact re-cropped box the bank embedded."""
        import cv2

        from service.engine.templates import rotate_about

        record = self.get_object(object_id)
        if record.status != status.READY or object_id not in self.engine.object_ids:
            raise ObjectNotReady(f"object {object_id} is {record.status}; templates exist once it is ready")
        if not 0 <= index < record.template_count:
            raise ObjectNotFound(f"object {object_id} has templates 0..{record.template_count - 1}, not {index}")
        templates = self.engine.templates(object_id)
        view, angle = int(templates.view_index[index]), float(templates.inplane_deg[index])
        path = self.layout.view_preview_png(object_id, view)
        if not path.is_file():
            raise ObjectNotFound(f"template image {index} of object {object_id} is not on disk")
        if angle == 0:
            return path.read_bytes()
        preview = cv2.imread(str(path), cv2.IMREAD_COLOR)
        rotated = rotate_about(preview, np.array(preview.shape[1::-1]) / 2.0, angle)
        ok, encoded = cv2.imencode(".png", rotated)
        return encoded.tobytes()

    def _serve(self, object_id: str, name: str, bank) -> None:
        self.engine.add_bank(object_id, name, bank)

    # ------------------------------------------------------------------ build worker side
    def _worker(self):
        from service.engine.render import RenderWorker

        with self._render_worker_lock:
            if self._render_worker is None:
                self._render_worker = RenderWorker(backend=self.settings.render_backend)
            return self._render_worker

    def _build_bank(self, job: BuildJob, progress):
        from service.engine.templates import TemplateSpec

        mesh = load_mesh(self.layout.mesh_path(job.object_id, job.mesh_ext), file_type=job.mesh_ext,
                         units=job.units, max_faces=self.settings.max_faces, name=job.name)
        spec = TemplateSpec(views=job.views, inplane_step_deg=job.inplane_step_deg,
                            render_size=self.settings.render_size, crop_margin=self.settings.crop_margin)
        return self.engine.build_bank(mesh, spec, self._worker(), progress=progress, keep_previews=True,
                                      model=self._build_model())

    def _build_model(self):
        """The build worker's own session of the served model, made in that thread so that ONNX Runtime's
        threads inherit its lower priority (``Settings.build_nice``)."""
        from service.inference.onnx_model import FeatureModel

        if self._builds_model is None:
            self._builds_model = FeatureModel.load(Path(self.settings.model),
                                                   intra_threads=self.settings.ort_intra_threads,
                                                   inter_threads=self.settings.ort_inter_threads)
            if self._builds_model.hash != self.engine.model_info["hash"]:
                raise ModelError("the model folder changed on disk since start-up; restart the service")
        return self._builds_model

    def _commit_bank(self, job: BuildJob, built) -> int:
        """Write the view previews and the bank (atomically, last: its presence means complete), then
        serve it. Runs under jobs.commit_lock."""
        from service.engine.bank import save_bank

        bank, previews = built
        template_count = _template_count(bank)
        if previews is not None:
            _write_view_previews(self.layout, job.object_id, previews)
        save_bank(self.layout.bank_path(job.object_id), bank)
        # Served before it is marked ready, so a client that sees "ready" can always /pose it; if marking
        # fails the object is withdrawn again and the job is marked failed.
        self._serve(job.object_id, job.name, bank)
        try:
            self.repository.set_object_status(object_id=job.object_id, status=status.READY, progress=1.0,
                                              template_count=template_count, model_hash=bank.model_hash)
        except Exception:
            self.engine.remove(job.object_id)
            raise
        return template_count

    # ------------------------------------------------------------------ pose
    @asynccontextmanager
    async def admit_pose(self, before_refusal=None):
        """Bounded admission for /pose: the (limit+1)-th concurrent request gets 503 + Retry-After now.

        ``before_refusal``: an async callable awaited before refusing (the route drains the upload with it)."""
        if not self.admission.try_enter():
            self.metrics.pose_shed.inc()
            if before_refusal is not None:
                await before_refusal()
            raise Overloaded(f"{self.admission.limit} /pose requests are already in flight; retry shortly")
        try:
            yield
        finally:
            self.admission.leave()

    async def estimate_pose_async(self, request) -> dict:
        """Cheap id checks on the event loop, then decode + estimate on the bounded pose thread pool."""
        self.check_object_ids(request.object_ids)
        if self._pose_limiter is None:
            self._pose_limiter = anyio.CapacityLimiter(self.settings.pose_threads)
        call = functools.partial(self.estimate_pose, image_bytes=request.image_bytes, bbox=request.bbox,
                                 K=request.K, mask_bytes=request.mask_bytes, object_ids=request.object_ids,
                                 top_k=request.top_k)
        return await anyio.to_thread.run_sync(call, limiter=self._pose_limiter)

    def check_object_ids(self, object_ids: list[str] | None) -> None:
        """Before any decoding: 409 when nothing is served, 404 unknown id, 409 known but not ready."""
        if not self.readiness.ready:
            raise NotReady(self.readiness.reason or "not ready")
        served = set(self.engine.object_ids)
        if not served:
            raise NoObjects("no object is registered and ready; POST /objects first")
        for object_id in object_ids or ():
            if object_id in served:
                continue
            record = self.repository.get_object(object_id=object_id) if is_object_id(object_id) else None
            if record is None:
                raise ObjectNotFound(f"no object with id {object_id!r}")
            raise ObjectNotReady(f"object {object_id} is {record.status}, not ready")

    def estimate_pose(self, *, image_bytes: bytes, bbox: object, K: object, mask_bytes: bytes | None,
                      object_ids: list[str] | None, top_k: int) -> dict:
        """Decode + validate + estimate. CPU-bound: called in a worker thread."""
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        image = inputs.decode_image(image_bytes, max_pixels=self.settings.max_image_pixels)
        height, width = image.shape[:2]
        box = None if bbox is None else inputs.parse_bbox(bbox, image_size=(width, height))
        intrinsics = None if K is None else inputs.parse_intrinsics(K)
        mask = None
        if mask_bytes is not None:
            mask = inputs.decode_mask(mask_bytes, image_shape=(height, width),
                                      max_pixels=self.settings.max_image_pixels)
        timing["decode"] = round((time.perf_counter() - t0) * 1000, 3)
        estimate = self.engine.estimate(image, bbox=box, K=intrinsics, mask=mask, object_ids=object_ids,
                                        top_k=top_k)
        timing.update({k: float(v) for k, v in estimate.timing_ms.items()})
        timing["total"] = round((time.perf_counter() - t0) * 1000, 3)
        for stage, ms in timing.items():
            self.metrics.pose_stage.labels(stage=stage).observe(ms / 1000)
        if not estimate.candidates:
            raise NoObjects("no candidate matched")
        candidates = [_candidate_dict(c) for c in estimate.candidates]
        return {**candidates[0], "candidates": candidates, "model": dict(self.engine.model_info),
                "timing_ms": timing}

    # ------------------------------------------------------------------ metrics
    def _refresh_gauges(self) -> None:
        try:
            if self.jobs is not None:
                self.metrics.job_queue_depth.set(self.jobs.depth)
            if self.repository is not None:
                self.metrics.set_object_counts(self.repository.count_by_status(), status.OBJECT_STATUSES)
            if self.engine is not None:
                self.metrics.templates.set(_served_template_count(self.engine))
            self.metrics.ready.set(1 if self.readiness.ready else 0)
            self.metrics.pose_in_flight.set(self.admission.in_flight)
        except Exception:  # metrics must never break a request or a job
            log.debug("gauge refresh failed", exc_info=True)


def _candidate_dict(candidate) -> dict:
    R = np.asarray(candidate.R_m2c, dtype=np.float64)
    translation = candidate.translation_mm
    return {
        "object_id": candidate.object_id,
        "object_name": candidate.object_name,
        "score": float(candidate.score),
        "rotation": {"matrix": R.tolist(), "quaternion": np.asarray(candidate.quaternion, float).tolist(),
                     "frame": candidate.frame},
        "translation_mm": None if translation is None else np.asarray(translation, float).tolist(),
        "template_index": int(candidate.template_index),
    }


def _template_count(bank) -> int:
    return int(len(bank))


def _served_template_count(engine) -> int:
    counter = getattr(engine, "template_count", None)
    if counter is None:
        return 0
    return int(counter() if callable(counter) else counter)


def _write_view_previews(layout: DataLayout, object_id: str, previews: np.ndarray) -> None:
    """One PNG per view into a temp folder, then renamed into place, so the folder is whole or absent."""
    import cv2

    final = layout.templates_dir(object_id)
    staging = final.with_name(final.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for view, rgb in enumerate(previews):
        ok, encoded = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
        if not ok:
            raise RuntimeError(f"could not encode the preview of view {view}")
        (staging / layout.view_preview_png(object_id, view).name).write_bytes(encoded.tobytes())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)


__all__ = ["PoseAdmission", "Runtime"]
