"""Objects: register a mesh (checked, stored, queued), build its bank in the background, commit and serve it,
list, inspect and delete, and serve its template images.

The build side runs on ``JobRunner``'s one worker thread: ``build`` renders and embeds (``PoseEngine.build_bank``
with the worker's own, lower-priority model session), ``commit`` writes the previews and the bank (the bank
last: its presence means complete), serves it, then marks the object ready.

Every file goes through the bank store (``service/store/blobs.py``): with the folder store that is ``data_dir``
itself; with an S3 store a file is published (uploaded) once written and fetched (downloaded into ``data_dir``,
this replica's cache) where it is read and not yet local.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import cv2
import numpy as np

from service.atomic import atomic_write_bytes
from service.config import Settings
from service.engine.geometry.viewpoints import HEMISPHERES, MAX_LEVEL, count_templates
from service.engine.render.coarse_mesh import CoarseMesh, coarse_mesh
from service.engine.render.mesh import Mesh, load_mesh_upload
from service.engine.render.templates import rotate_about
from service.errors import (
    EmptyMesh,
    InvalidInput,
    ModelError,
    ObjectNotFound,
    ObjectNotReady,
    PayloadTooLarge,
    QueueFull,
    StoreUnavailable,
    UnsupportedMeshFormat,
)
from service.jobs import BuildJob, JobRunner, SharedJobRunner
from service.store import previews
from service.store.blobs import FolderStore, S3Store
from service.store.files import MESH_EXTENSIONS, DataLayout, is_object_id
from service.store.repository import IN_PROGRESS, READY, ObjectRecord, Repository

if TYPE_CHECKING:
    from service.engine.render.renderer import RenderWorker
    from service.inference.onnx_model import FeatureModel

log = logging.getLogger(__name__)

UNITS = ("mm", "cm", "m")
# A request's viewpoint set, as openapi.yaml states it (parse_views, which also reads the settings, is laxer);
# one digit, as MAX_LEVEL is 4.
VIEWS_PATTERN = rf"^[ \t]*(?:{'|'.join(HEMISPHERES)})-0*[0-{MAX_LEVEL}][ \t]*$"
_VIEWS = re.compile(VIEWS_PATTERN.removeprefix("^").removesuffix("$"))
# The coarse copy a browser draws the outline from: small enough to send and project on every pose.
COARSE_MESH_MAX_FACES = 3000
# A name keeps one character once stripped; stated for the ASCII white space JSON Schema engines agree on.
NAME_PATTERN = r"[^ \t\n\r\f\v]"


class ObjectService:
    """The object use-cases over one store, engine and build queue. ``on_change`` refreshes the metrics."""

    def __init__(self, *, settings: Settings, layout: DataLayout, repository: Repository, engine,
                 on_change: Callable[[], None], shared_queue=None, worker_id: str | None = None,
                 on_committed: Callable[[str], None] | None = None, bank_store: FolderStore | S3Store | None = None):
        """With ``shared_queue`` (``postgres.SharedBuildQueue``) builds come from the replicas' shared queue,
        and a committed bank is served by ``on_committed(object_id)`` (the runtime's sync) rather than here.
        ``bank_store`` is where the object files are published and fetched (default: the folder itself)."""
        self.settings = settings
        self.layout = layout
        self.bank_store = bank_store or FolderStore()
        self.repository = repository
        self.engine = engine
        self._on_change = on_change
        self._render_worker: RenderWorker | None = None
        self._render_worker_lock = threading.Lock()
        self.builds_model: FeatureModel | None = None  # the build thread's own model session, made on its first build
        runner: dict[str, Any] = dict(repository=repository, layout=layout, build=self.build, commit=self.commit,
                                      queue_size=settings.job_queue_size, on_change=on_change,
                                      nice=settings.build_nice)
        self.shared = shared_queue is not None
        self.jobs: JobRunner
        if shared_queue is None:
            self.jobs = JobRunner(**runner)
        else:
            assert worker_id is not None and on_committed is not None
            self.jobs = SharedJobRunner(queue=shared_queue, worker_id=worker_id, on_committed=on_committed,
                                        **runner)

    def start(self) -> None:
        self.jobs.start()

    def close(self) -> None:
        self.jobs.stop()
        with self._render_worker_lock:
            if self._render_worker is not None:
                self._render_worker.close()
                self._render_worker = None

    # ------------------------------------------------------------------ API side
    def register(self, *, filename: str | None, stream: BinaryIO, name: str, units: str | None,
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
        # Parse now so a garbage file is a 422 in this response rather than a failed job later, and the record
        # says at once what was understood (units, size, appearance) and what the user should know.
        mesh = self._load(data, ext, units, name)

        object_id, job_id = uuid.uuid4().hex, uuid.uuid4().hex
        mesh_path = self.layout.mesh_path(object_id, ext)
        atomic_write_bytes(mesh_path, data)
        try:
            # Published before the job is queued, so whichever replica claims it can fetch the mesh.
            self.bank_store.publish(mesh_path)
            record = self.repository.create_object(object_id=object_id, job_id=job_id, name=name, mesh_ext=ext,
                                                   units=mesh.source_units, views=views, inplane_step_deg=step,
                                                   mesh_info=mesh.info(), warnings=mesh.warnings())
        except Exception:
            self._discard_files(object_id)
            raise
        try:
            self.jobs.submit(BuildJob(job_id=job_id, object_id=object_id, name=name, mesh_ext=ext, units=units,
                                      views=views, inplane_step_deg=step))
        except QueueFull:
            self.repository.delete_object(object_id=object_id)
            self._discard_files(object_id)
            raise
        self._on_change()
        return record

    def get(self, object_id: str) -> ObjectRecord:
        record = self.repository.get_object(object_id=object_id) if is_object_id(object_id) else None
        if record is None:
            raise ObjectNotFound(f"no object with id {object_id!r}")
        return record

    def list(self) -> list[ObjectRecord]:
        return self.repository.list_objects()

    def delete(self, object_id: str) -> None:
        """Stop serving, cancel a queued/running build, drop the row and the files."""
        record = self.get(object_id)
        with self.jobs.commit_lock:
            if record.status in IN_PROGRESS:
                self.jobs.cancel(object_id)
            if object_id in self.engine.object_ids:
                with contextlib.suppress(ObjectNotFound):  # replicas: the change listener removed it meanwhile
                    self.engine.remove(object_id)
            self.repository.delete_object(object_id=object_id)
            self._discard_files(object_id)
        self._on_change()

    def _discard_files(self, object_id: str) -> None:
        """Remove an object's files from the bank store, then from the local folder. The object's row is gone
        (or was never made) by now, so keys the store fails to delete are only garbage: logged with their
        prefix, never an error for the request."""
        try:
            self.bank_store.remove_object(object_id)
        except StoreUnavailable as exc:
            log.error("object %s: its files stay in the bank store (delete them by hand): %s", object_id,
                      exc.message)
        self.layout.remove_object(object_id)

    def template_png(self, object_id: str, index: int) -> bytes:
        """PNG of template ``index``: its view's preview crop (stored at build time), rotated by the
        template's in-plane angle."""
        record = self.get(object_id)
        if record.status != READY or object_id not in self.engine.object_ids:
            raise ObjectNotReady(f"object {object_id} is {record.status}; templates exist once it is ready")
        if not 0 <= index < record.template_count:
            raise ObjectNotFound(f"object {object_id} has templates 0..{record.template_count - 1}, not {index}")
        templates = self.engine.templates(object_id)
        view = int(templates.view_index[index])
        self.bank_store.fetch(self.layout.view_preview_png(object_id, view))  # a replica that did not build it
        image = template_png(previews.view_preview(self.layout, object_id, view), float(templates.inplane_deg[index]))
        if image is None:
            raise ObjectNotFound(f"template image {index} of object {object_id} is not on disk")
        return image

    def coarse_mesh(self, object_id: str) -> tuple[CoarseMesh, np.ndarray]:
        """The object's mesh as the engine sees it (millimetres, centred at its bounding-box centre), reduced
        to at most ``COARSE_MESH_MAX_FACES`` faces, and the full mesh's bounds ((2, 3): min, max). Any
        status: the mesh is stored at registration."""
        record = self.get(object_id)
        path = self.layout.mesh_path(object_id, record.mesh_ext)
        try:
            if not self.bank_store.fetch(path):
                raise FileNotFoundError(path)
            data = path.read_bytes()
        except FileNotFoundError:  # deleted since the lookup
            raise ObjectNotFound(f"no object with id {object_id!r}") from None
        mesh = self._load(data, record.mesh_ext, record.units, record.name).trimesh
        return coarse_mesh(mesh.vertices, mesh.faces, COARSE_MESH_MAX_FACES), np.asarray(mesh.bounds)

    def render_mesh(self, object_id: str) -> Mesh | None:
        """The object's stored mesh as its templates were rendered from (the refinement renders it), or None
        where it cannot be read (deleted meanwhile, or unreadable: logged)."""
        try:
            record = self.get(object_id)
            path = self.layout.mesh_path(object_id, record.mesh_ext)
            if not self.bank_store.fetch(path):
                return None
            return self._load(path.read_bytes(), record.mesh_ext, record.units, record.name)
        except ObjectNotFound:
            return None
        except Exception as exc:  # a stored mesh that no longer loads: no refinement for it, never a failed pose
            log.warning("object %s: its mesh cannot be loaded for refinement: %s", object_id, exc)
            return None

    def _load(self, data: bytes, ext: str, units: str | None, name: str):
        """The upload as a Mesh; its references come from its own archive only, never from the disk."""
        return load_mesh_upload(data, ext, units=units, max_faces=self.settings.max_faces, name=name,
                                max_archive_bytes=self.settings.max_mesh_archive_bytes)

    # ------------------------------------------------------------------ build worker side
    def _worker(self):
        from service.engine.render.renderer import RenderWorker

        with self._render_worker_lock:
            if self._render_worker is None:
                self._render_worker = RenderWorker(backend=self.settings.render_backend)
            return self._render_worker

    def _build_model(self):
        """The build worker's own session of the served model, made in that thread so that ONNX Runtime's
        threads inherit its lower priority (``Settings.build_nice``)."""
        from service.inference.onnx_model import FeatureModel

        if self.builds_model is None:
            model = FeatureModel.load(Path(self.settings.model), intra_threads=self.settings.ort_intra_threads,
                                      inter_threads=self.settings.ort_inter_threads,
                                      providers=self.settings.ort_providers,
                                      providers_required=self.settings.ort_providers_required)
            if model.hash != self.engine.model_info["hash"]:
                raise ModelError("the model folder changed on disk since start-up; restart the service")
            self.builds_model = model
        return self.builds_model

    def build(self, job: BuildJob, progress):
        """Render and embed ``job``'s templates: (bank, previews). Runs on the build thread."""
        from service.engine.render.templates import TemplateSpec

        mesh_path = self.layout.mesh_path(job.object_id, job.mesh_ext)
        if not self.bank_store.fetch(mesh_path):  # registered on another replica: fetched from the store
            raise ObjectNotFound(f"the mesh of object {job.object_id} is in neither {mesh_path} nor the bank store")
        mesh = self._load(mesh_path.read_bytes(), job.mesh_ext, job.units, job.name)
        spec = TemplateSpec(views=job.views, inplane_step_deg=job.inplane_step_deg,
                            render_size=self.settings.render_size, crop_margin=self.settings.crop_margin)
        return self.engine.build_bank(mesh, spec, self._worker(), progress=progress, keep_previews=True,
                                      model=self._build_model())

    def commit(self, job: BuildJob, built) -> int:
        """Write and publish the view previews and the bank (atomically, last: its presence means complete),
        then serve it, then mark it ready (replicas: mark it ready; the runtime serves it once that is
        committed). With an S3 store the bank's upload has returned before the object is marked ready, so a
        ready object's bank is whole in the store. Runs under jobs.commit_lock (replicas: also holding the
        job's row). Returns the template count."""
        from service.engine.match.bank import compact_bank, load_bank, save_bank

        bank, view_previews = built
        template_count = len(bank)
        if view_previews is not None:
            previews.write_view_previews(self.layout, job.object_id, view_previews)
            self.bank_store.publish_folder(self.layout.templates_dir(job.object_id))
        bank = compact_bank(bank)
        save_bank(self.layout.bank_path(job.object_id), bank)
        self.bank_store.publish(self.layout.bank_path(job.object_id))
        if self.shared:
            # Replicas: marked ready inside the job runner's transaction, served after it commits (on_committed).
            self.repository.set_object_status(object_id=job.object_id, status=READY, progress=1.0,
                                              template_count=template_count, model_hash=bank.model_hash)
            return template_count
        # Served before it is marked ready, so a client that sees "ready" can always /pose it; if marking
        # fails the object is withdrawn again and the job is marked failed.
        if self.settings.bank_mmap:  # served from the file, as after a restart
            bank = load_bank(self.layout.bank_path(job.object_id), bank.model_hash, mmap=True)
        self.engine.add_bank(job.object_id, job.name, bank)
        try:
            self.repository.set_object_status(object_id=job.object_id, status=READY, progress=1.0,
                                              template_count=template_count, model_hash=bank.model_hash)
        except Exception:
            self.engine.remove(job.object_id)
            raise
        return template_count


def template_png(preview: bytes | None, inplane_deg: float) -> bytes | None:
    """PNG bytes of a template: its view's preview (``preview``, PNG) rotated by its in-plane angle about the
    centre (the framing is the rotated preview's, not the exact re-cropped box the bank embedded). None without a
    preview."""
    if preview is None or inplane_deg == 0:
        return preview
    decoded = cv2.imdecode(np.frombuffer(preview, np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise RuntimeError("a template preview does not decode")
    rotated = rotate_about(decoded, np.array(decoded.shape[1::-1]) / 2.0, inplane_deg)
    ok, encoded = cv2.imencode(".png", rotated)
    if not ok:
        raise RuntimeError("could not encode a template image")
    return encoded.tobytes()
