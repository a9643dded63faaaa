"""The pose engine: the whole data path in one place.

Registration: mesh → views → renders (RenderWorker) → in-plane crops → ONNX descriptors → TemplateBank.
Query: image + box → square crop → ONNX descriptors → masked matching against every served template →
template pose, refined between the best templates → off-axis correction (with K) → rotation, quaternion and
translation → calibrated confidence. While that confidence is low, the same path runs again from the box scaled
by each further ``search_scales`` factor, then moved by each ``search_shifts`` fraction, and the most confident
answer is kept (``search_keeps``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TypeVar, cast

import numpy as np

from service.config import Settings
from service.engine.geometry.crop import CropBox, mask_to_grid, search_boxes, square_box, square_crop, validate_box
from service.engine.geometry.rotations import (
    check_intrinsics,
    geodesic_deg,
    ray_alignment_rotation,
    refine_rotation,
    rotmat_to_quat,
    translation_from_boxes,
)
from service.engine.geometry.viewpoints import template_rotations
from service.engine.match.bank import CompactBank, TemplateBank, compact_bank
from service.engine.match.mapped import mapping_of, physical_memory_bytes, will_need_segments
from service.engine.match.matching import (
    BankIndex,
    Match,
    PreparedBank,
    ScoredTemplates,
    score_templates,
    top_matches,
)
from service.engine.match.routing import ObjectRouter
from service.engine.pose.alignment import Warp, aligned_square, best_warp, warp_grid
from service.engine.pose.confidence import Calibrator, match_evidence
from service.engine.pose.correspondence import (
    CorrespondencePose,
    cell_correspondences,
    grid_to_image,
    lift_cells,
    pnp_pose,
    pnp_refine,
    template_lean,
    translation_given_rotation,
)
from service.engine.pose.refinement import RefinementConfig, refine_pose
from service.engine.render.mesh import Mesh
from service.engine.render.renderer import RENDERER_VERSION, RenderWorker
from service.engine.render.templates import TemplateSpec, iter_template_crops, render_setup
from service.errors import InvalidInput, ObjectNotFound
from service.inference.onnx_model import FeatureModel

logger = logging.getLogger(__name__)

Progress = Callable[[str, float], None]
T = TypeVar("T")
RENDER_CHUNK_VIEWS = 16  # views rendered per call, so the first crops are embedded while the rest render
RENDER_MESHES_KEPT = 32  # meshes the refinement keeps loaded (least recently used dropped)
MODEL_POINTS = 2000  # model vertices the refinement projects for its crops and checks


_EXHAUSTED = object()


def prefetch_next(items: Iterator[T]) -> Iterator[T]:
    """Yield ``items`` in order while the next one is computed in a background thread.

    Bank building crops one view's in-plane copies (OpenCV) while ONNX Runtime embeds the previous view's;
    both release the GIL, so the two overlap. An exception raised computing an item is raised here, at that
    item.
    """
    with ThreadPoolExecutor(1, thread_name_prefix="posebank-prefetch") as pool:
        pending = pool.submit(next, items, _EXHAUSTED)
        while (item := pending.result()) is not _EXHAUSTED:
            pending = pool.submit(next, items, _EXHAUSTED)
            yield cast(T, item)


@dataclass
class Candidate:
    """One pose hypothesis.

    Attributes:
        R_m2c: (3, 3) object→camera rotation, OpenCV axes. ``frame`` says which camera: ``"camera"`` (the
            full image's, when K was given) or ``"crop"`` (a virtual camera looking through the crop centre).
            It is template ``template_index``'s pose refined towards its best-scoring neighbours
            (``geometry.refine_rotation``), or that pose as is with ``refine_candidates`` 0.
        quaternion: (4,) (w, x, y, z) of R_m2c.
        translation_mm: (3,) t_m2c in mm in the full camera frame, only when K was given.
        pose_source: "correspondences" when the cell pairs solved the pose (``Settings.pose_from``: "pnp" the
            rotation and translation, "translation" the translation only), else "templates" (the refined
            templates' rotation and, with K, the translation from the box).
        pair_inliers, pairs: the correspondence solve's inliers among its cell pairs (0, 0 where none ran).
        evidence: (len(confidence.EVIDENCE),) what the engine knew of this match (``match_evidence``).
        refinement: what the render-and-compare refinement did (``PoseEngine.refine``): ``status`` "refined"
            (``pose_source`` is then "refined"), "kept" (the coarse pose kept, ``reason`` says why) or "skipped"
            (not run: ``reason`` "off", "no_intrinsics" or "no_mesh"), with its passes, PnP inliers and pairs and
            the render-and-compare agreement; None where refinement was not asked for.
        confidence: calibrated P(right object and rotation error < 15°); None when the model has no
            calibration.
    """

    object_id: str
    object_name: str
    template_index: int
    score: float
    R_m2c: np.ndarray
    quaternion: np.ndarray
    frame: str
    translation_mm: np.ndarray | None
    evidence: np.ndarray
    confidence: float | None
    pose_source: str = "templates"
    pair_inliers: int = 0
    pairs: int = 0
    refinement: dict | None = None


class StageTimer:
    """Milliseconds per named stage, summed over every time a stage runs (``with timer("features"): ...``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - started

    def rounded(self) -> dict[str, float]:
        return {stage: round(seconds * 1e3, 3) for stage, seconds in self.seconds.items()}


@dataclass
class PoseEstimate:
    """The candidates, best first; the time of each stage; the centre (u, v) of the crop the answer was
    read from (the given box's square, or the alignment's re-crop), in the image's pixels; and how many of the
    box search's scaled boxes were tried."""

    candidates: list[Candidate]
    timing_ms: dict[str, float]
    crop_centre: np.ndarray
    boxes_tried: int = 1

    @property
    def best(self) -> Candidate:
        return self.candidates[0]


@dataclass(frozen=True)
class ServedTemplates:
    """What the engine keeps of a served bank: each template's pose, view, in-plane angle and box, the render
    facts translation needs, and its masked cells' object-frame points. Its descriptors live in the index once
    prepared (only the masked rows); the dense float16 grid they came from is larger, and nothing reads it
    again, so it is not kept.

    Attributes: as ``TemplateBank``'s of the same names; ``cell_points`` and ``row_offsets`` (N + 1,) as the
    compact bank's (template n's points are rows [row_offsets[n], row_offsets[n + 1])), None without points.
    """

    R_m2c: np.ndarray
    view_index: np.ndarray
    inplane_deg: np.ndarray
    boxes: np.ndarray
    meta: dict
    cell_points: np.ndarray | None = None
    row_offsets: np.ndarray | None = None

    _points_mapping: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:  # frozen: set once, as the dataclass's own __init__ would
        object.__setattr__(self, "_points_mapping", None if self.cell_points is None else mapping_of(self.cell_points))

    @classmethod
    def of(cls, bank: CompactBank) -> ServedTemplates:
        return cls(bank.R_m2c, bank.view_index, bank.inplane_deg, bank.boxes, bank.meta, bank.cell_points,
                   bank.prepared.masked.offsets if bank.cell_points is not None else None)

    def __len__(self) -> int:
        return len(self.R_m2c)

    def square_side(self, template: int) -> float:
        """Side in render pixels of the square template ``template`` was cut from (``inplane_crops``): the
        spec's metric crop at the render distance, or ``square_box`` of its silhouette box and the spec's margin.
        Only banks built with cell points are asked (their meta has the spec)."""
        spec = self.meta["spec"]
        if spec.get("metric_crop_mm") is not None:
            return float(self.meta["focal_px"]) * float(spec["metric_crop_mm"]) / float(self.meta["distance_mm"])
        return float(square_box(self.boxes[template], float(spec["crop_margin"])).side)

    def will_read_points(self, templates: list[int]) -> None:
        """Where the cell points are memory-mapped, have the kernel read those of ``templates`` ahead, together
        (``mapped.will_need_segments``)."""
        points, offsets = self.cell_points, self.row_offsets
        if self._points_mapping is not None and points is not None and offsets is not None and templates:
            will_need_segments(self._points_mapping, offsets, np.asarray(templates), points.shape[1] * points.itemsize)

    def points_of(self, template: int) -> np.ndarray | None:
        """(M, 3) float32 object-frame points of template ``template``'s masked cells (NaN where no depth)."""
        if self.cell_points is None or self.row_offsets is None:
            return None
        return self.cell_points[self.row_offsets[template]:self.row_offsets[template + 1]].astype(np.float32)


@dataclass
class _Answer:
    """One crop's answer inside ``PoseEngine.estimate``: its candidates, the centre of the crop they were read
    from, and the best template's score (what the box search compares)."""

    candidates: list[Candidate]
    crop_centre: np.ndarray
    best_score: float


@dataclass
class _Served:
    name: str
    templates: ServedTemplates
    prepared: PreparedBank  # views into the current index's arrays once it is built (no second copy)


class PoseEngine:
    """Holds the feature model and every served bank; thread-safe for concurrent ``estimate`` calls."""

    def __init__(self, model: FeatureModel, settings: Settings | None = None,
                 mesh_source: Callable[[str], Mesh | None] | None = None):
        """``mesh_source``: object id → the object's mesh (mm, centred, as its bank was rendered from), or None
        where it has none; the refinement renders it. None: no refinement."""
        self.model = model
        self.settings = settings or Settings()
        self.mesh_source = mesh_source
        self._render_meshes: OrderedDict[str, tuple[Mesh, np.ndarray]] = OrderedDict()
        self._render_worker: RenderWorker | None = None
        self._render_lock = threading.Lock()
        self._lock = threading.Lock()
        self._served: dict[str, _Served] = {}
        self._order: list[str] = []
        self._index = BankIndex.build([])
        self.router = ObjectRouter(self.settings.route_objects, self.settings.route_candidates_per_object,
                                   self.model.grid, objects_max=self.settings.route_objects_max,
                                   share=self.settings.route_share)
        self.calibrator = Calibrator.from_manifest(model.manifest.get("confidence"))
        # banks without cell points (format 2) have no pair evidence: their answers use this one where the
        # manifest has it (fitted on the same answers without the pair evidence), else the main one
        self.calibrator_without_pairs = Calibrator.from_manifest(model.manifest.get("confidence_without_pairs"))

    # ---------------------------------------------------------------- registry
    @property
    def model_info(self) -> dict[str, str]:
        return {"name": self.model.name, "hash": self.model.hash}

    @property
    def object_ids(self) -> list[str]:
        return list(self._order)

    def templates(self, object_id: str) -> ServedTemplates:
        """The served templates of ``object_id`` (read-only by convention); ObjectNotFound if not served."""
        served = self._served.get(object_id)
        if served is None:
            raise ObjectNotFound(f"object {object_id} is not served")
        return served.templates

    @property
    def index(self) -> BankIndex:
        """The stacked index queries are matched against now (replaced, never mutated, on add/remove)."""
        return self._index

    @property
    def template_count(self) -> int:
        return len(self._index)

    def add_bank(self, object_id: str, name: str, bank: TemplateBank | CompactBank) -> None:
        """Serve ``bank`` from the next request on (replaces an object with the same id). The engine keeps
        its poses and its prepared descriptors, not ``bank`` itself: save it first if it must last."""
        self.add_banks([(object_id, name, bank)])

    def add_banks(self, banks: list[tuple[str, str, TemplateBank | CompactBank]]) -> None:
        """``add_bank`` for several (object_id, name, bank) at once, rebuilding the index once (start-up)."""
        served = []
        for object_id, name, bank in banks:
            if bank.model_hash != self.model.hash:
                raise InvalidInput(f"bank for {object_id} was built with another model ({bank.model_hash[:12]})")
            compact = compact_bank(bank)
            if compact.grid != self.model.grid:
                raise InvalidInput(f"bank grid {compact.grid} != model grid {self.model.grid}")
            served.append((object_id, _Served(name, ServedTemplates.of(compact), compact.prepared)))
        with self._lock:
            for object_id, entry in served:
                self._served[object_id] = entry
                self._render_meshes.pop(object_id, None)  # a new bank: its mesh may be new too
                if object_id not in self._order:
                    self._order.append(object_id)
            self._rebuild_index()
            self.router.add([(object_id, entry.prepared.masked) for object_id, entry in served], self._index)

    def remove(self, object_id: str) -> None:
        with self._lock:
            if self._served.pop(object_id, None) is None:
                raise ObjectNotFound(f"object {object_id} is not served")
            self._order.remove(object_id)
            self.router.remove(object_id)
            self._rebuild_index()
            self._render_meshes.pop(object_id, None)

    def _rebuild_index(self) -> None:
        # Readers take a reference to the old index, so swapping it in is atomic for them.
        entries = [(oid, self._served[oid].name, self._served[oid].prepared) for oid in self._order]
        # With the first stage routing, the coarse stage scores only the routed objects, in numpy: an ORT
        # session holding every object's coarse weights would go unused.
        int8_coarse = self.settings.coarse_int8 and not self.router.routes(len(entries))
        index = BankIndex.build(entries, int8_coarse=int8_coarse, threads=self.settings.ort_intra_threads)
        index.few_coarse_8bit = self.settings.coarse_int8
        index.read_ahead = self.settings.bank_read_ahead == "on" or (
            self.settings.bank_read_ahead == "auto"
            and sum(rows.mapped_bytes for rows in index.masked) > physical_memory_bytes() / 2)
        self._index = index
        # Each object's prepared arrays now point into the new index, so the stacked copy is the only one;
        # the previous index lives on only while a query still reads it.
        for slot, oid in enumerate(self._order):
            self._served[oid].prepared = self._index.prepared(slot)

    # ---------------------------------------------------------------- registration
    def build_bank(self, mesh, spec: TemplateSpec, worker, progress: Progress | None = None,
                   keep_previews: bool = False, model: FeatureModel | None = None,
                   ) -> tuple[TemplateBank, np.ndarray | None]:
        """Render, crop and embed every template of ``mesh``.

        The three overlap: views are rendered ``RENDER_CHUNK_VIEWS`` at a time a chunk ahead, and each view's
        in-plane crops are cut while the previous view is embedded (``prefetch_next``). The descriptors are the
        same as built one stage after the other (benchmarks/bench_bank_build.py times it).

        Args:
            mesh: a loaded ``service.engine.render.mesh.Mesh`` (mm, centred).
            spec: template set; its crop size is replaced by the model's input size.
            worker: the RenderWorker that owns the GL context.
            progress: called in this thread with ("rendering", 0.0) at the start, then ("embedding", share of
                views embedded) after each view: the embedding sets the pace, and the rendering runs ahead of it.
            keep_previews: also return the in-plane-0 crop of every view, (V, S, S, 3) uint8.
            model: the session that embeds the templates: a second load of the engine's model (same hash),
                so a build's ONNX Runtime threads can run at a lower priority than the queries'; None = the
                engine's own.

        Returns:
            (bank, previews or None).
        """
        report = progress or (lambda stage, fraction: None)
        model = model or self.model
        if model.hash != self.model.hash:
            raise ValueError(f"build model {model.hash[:12]} is not the engine's model {self.model.hash[:12]}")
        spec = TemplateSpec(**{**spec.to_dict(), "crop_size": self.model.input_size})
        setup = render_setup(spec, mesh.diameter_mm)
        started = time.perf_counter()
        view_count = len(setup.R_m2c)
        render_seconds = 0.0

        def rendered_chunks():  # runs in prefetch_next's thread, a chunk ahead of the cropping
            nonlocal render_seconds
            for first in range(0, view_count, RENDER_CHUNK_VIEWS):
                chunk_started = time.perf_counter()
                renders = worker.render_views(mesh, setup.R_m2c[first:first + RENDER_CHUNK_VIEWS],
                                              np.array([0.0, 0.0, setup.distance_mm]), setup.K, setup.size, setup.size)
                render_seconds += time.perf_counter() - chunk_started
                yield first, renders

        def view_crops():  # a view ahead of the embedding
            for first, renders in prefetch_next(rendered_chunks()):
                yield from iter_template_crops(renders, setup, spec, first_view=first, grid=self.model.grid)

        report("rendering", 0.0)
        descriptors, masks, views, angles, boxes, squares, depths, previews = [], [], [], [], [], [], [], []
        embed_seconds = 0.0
        for view, crops in prefetch_next(view_crops()):
            embed_started = time.perf_counter()
            descriptors.append(model.embed(crops.crops, self.settings.embed_batch_size).astype(np.float16))
            embed_seconds += time.perf_counter() - embed_started
            masks.append(mask_to_grid(crops.masks, self.model.grid))
            views.append(np.full(len(crops.angles), view, np.int32))
            angles.append(crops.angles)
            boxes.append(crops.boxes)
            squares.append(crops.squares)
            depths.append(crops.depths)
            if keep_previews:
                previews.append(crops.crops[0])
            report("embedding", (view + 1) / view_count)
        R_m2c = template_rotations(setup.R_m2c, angles[0])
        points = lift_cells(np.concatenate(depths), np.concatenate(squares), setup.K, R_m2c, setup.distance_mm)
        bank = TemplateBank(
            descriptors=np.concatenate(descriptors),
            masks=np.concatenate(masks),
            R_m2c=R_m2c,
            view_index=np.concatenate(views),
            inplane_deg=np.concatenate(angles),
            boxes=np.concatenate(boxes).astype(np.float32),
            meta={
                "model_hash": self.model.hash,
                "model_name": self.model.name,
                "focal_px": setup.focal_px,
                "distance_mm": setup.distance_mm,
                "principal_point": setup.principal_point.tolist(),
                "diameter_mm": float(mesh.diameter_mm),
                "spec": spec.to_dict(),
                "renderer_version": RENDERER_VERSION,
                # rendering and cropping overlap the embedding, so these add up to more than build_s
                "render_s": round(render_seconds, 3),
                "embed_s": round(embed_seconds, 3),
                "build_s": round(time.perf_counter() - started, 3),
            },
            points=points.astype(np.float16),
        )
        logger.info("built %d templates for %s in %.1fs (render %.1fs and embed %.1fs, overlapped)", len(bank),
                    mesh.name, bank.meta["build_s"], bank.meta["render_s"], bank.meta["embed_s"])
        return bank, (np.stack(previews) if keep_previews else None)

    # ---------------------------------------------------------------- query
    def estimate(self, image: np.ndarray, bbox=None, K=None, mask=None, object_ids: list[str] | None = None,
                 top_k: int = 1, box_search: bool = True, refine: bool | None = None) -> PoseEstimate:
        """Pose of the object in ``image``.

        Args:
            image: (H, W, 3) uint8 RGB: a crop of the object, or a full image with ``bbox``.
            bbox: (4,) [x, y, w, h] of the object in ``image``; None means the whole image is the crop.
            K: (3, 3) intrinsics of ``image``; gives rotations in the camera frame and a translation.
            mask: optional (H, W) bool object mask; background pixels are blacked out like templates.
            object_ids: restrict the search to these objects.
            top_k: number of candidates returned.
            box_search: try the further boxes of ``search_scales`` and ``search_shifts`` while unsure; False: the
                first one only (the box as given), for boxes known to be exact or a tighter latency budget.
            refine: refine the answer's pose by render-and-compare (``refine``); None: where
                ``render_refine_passes`` is above 0.
        """
        timer = StageTimer()
        with timer("crop"):
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise InvalidInput(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
            height, width = image.shape[:2]
            box = validate_box([0, 0, width, height] if bbox is None else bbox, image.shape)
            if mask is not None:
                if mask.shape != (height, width):
                    raise InvalidInput(f"mask shape {mask.shape} must equal the image's {(height, width)}")
                image = image * mask[..., None].astype(np.uint8)
            K = None if K is None else check_intrinsics(K)
        index = self._index
        answer, tried = None, 0
        further_passes = self.settings.align_passes if self.settings.search_align_passes is None \
            else self.settings.search_align_passes
        if box_search:
            crop_sources = search_boxes(box, self.settings.search_scales, self.settings.search_shifts)
        else:
            crop_sources = search_boxes(box, self.settings.search_scales[:1], [])
        for crop_source in crop_sources:
            if answer is not None and not self._worth_searching(answer):
                break
            passes = self.settings.align_passes if tried == 0 else further_passes
            hypothesis = self._answer(image, crop_source, box, K, index, top_k, object_ids, timer, passes)
            tried += 1
            if answer is None or self._search_key(hypothesis) > self._search_key(answer):
                answer = hypothesis
        assert answer is not None  # search_scales has at least one factor
        if refine or (refine is None and self.settings.render_refine_passes > 0):
            with timer("refine"):
                self.refine(image, K, answer.candidates)
        return PoseEstimate(answer.candidates, timer.rounded(), answer.crop_centre, tried)

    # ---------------------------------------------------------------- refinement
    def refinement_config(self) -> RefinementConfig:
        s = self.settings
        return RefinementConfig(passes=max(s.render_refine_passes, 1), size=s.render_refine_size,
                                margin=s.render_refine_margin, pixel_step=s.render_refine_pixel_step,
                                inlier_px=s.render_refine_inlier_px)

    def refine(self, image: np.ndarray, K: np.ndarray | None, candidates: list[Candidate],
               config: RefinementConfig | None = None) -> None:
        """Refine the poses of the first ``render_refine_hypotheses`` candidates of the best one's object by
        render-and-compare (``engine.refinement.refine_pose``) and put the one whose render agrees best with the
        image first among them. A candidate's ``refinement`` says what happened; its pose changes only where the
        refinement rendered closer to the image than the coarse pose did (``pose_source`` "refined").

        ``candidates`` are changed in place. Needs K (the render is the camera's) and the object's mesh
        (``mesh_source``); without either every candidate is marked skipped. A tracker can pass a previous
        frame's pose as a candidate."""
        if not candidates:
            return
        config = config or self.refinement_config()
        best_object = candidates[0].object_id
        chosen = [c for c in candidates if c.object_id == best_object][:self.settings.render_refine_hypotheses]
        for candidate in candidates:
            candidate.refinement = {"status": "skipped", "reason": "not_a_hypothesis"}
        if K is None:
            for candidate in chosen:
                candidate.refinement = {"status": "skipped", "reason": "no_intrinsics"}
            return
        shape = self._render_mesh(best_object)
        if shape is None:
            for candidate in chosen:
                candidate.refinement = {"status": "skipped", "reason": "no_mesh"}
            return
        mesh, points = shape

        def render(R: np.ndarray, t: np.ndarray, camera: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
            result = self._renderer().render_views(mesh, R[None], t, camera, size, size)[0]
            return result.rgb, result.depth

        agreements = []
        for candidate in chosen:
            if candidate.translation_mm is None:
                candidate.refinement = {"status": "skipped", "reason": "no_intrinsics"}
                agreements.append(-np.inf)
                continue
            refined = refine_pose(image, K, candidate.R_m2c, candidate.translation_mm, points, render, config)
            candidate.refinement = {
                "status": "refined" if refined.refined else "kept", "reason": refined.reason,
                "coarse_pose_source": candidate.pose_source,
                "passes": refined.passes, "inliers": refined.inliers, "pairs": refined.pairs,
                "agreement": None if not np.isfinite(refined.agreement_after) else round(refined.agreement_after, 4),
                "agreement_before": None if not np.isfinite(refined.agreement_before)
                else round(refined.agreement_before, 4)}
            if refined.refined:
                candidate.R_m2c, candidate.translation_mm = refined.R_m2c, refined.t_m2c_mm
                candidate.quaternion = rotmat_to_quat(refined.R_m2c)
                candidate.pose_source = "refined"
            value = refined.agreement_after if refined.refined else refined.agreement_before
            agreements.append(value if np.isfinite(value) else -np.inf)
        if len(chosen) > 1:
            # the hypothesis that renders closest to the image leads; the others keep their order behind it
            winner = chosen[int(np.argmax(agreements))]
            if winner is not candidates[0]:
                candidates.remove(winner)
                candidates.insert(0, winner)

    def _render_mesh(self, object_id: str) -> tuple[Mesh, np.ndarray] | None:
        """The object's mesh and up to ``MODEL_POINTS`` of its vertices, loaded once through ``mesh_source``
        and kept (least recently used dropped past ``RENDER_MESHES_KEPT``); None without a mesh."""
        with self._render_lock:
            kept = self._render_meshes.get(object_id)
            if kept is not None:
                self._render_meshes.move_to_end(object_id)
                return kept
        if self.mesh_source is None:
            return None
        mesh = self.mesh_source(object_id)
        if mesh is None:
            return None
        vertices = np.asarray(mesh.trimesh.vertices, np.float64)
        step = max(1, len(vertices) // MODEL_POINTS)
        kept = (mesh, vertices[::step])
        with self._render_lock:
            self._render_meshes[object_id] = kept
            while len(self._render_meshes) > RENDER_MESHES_KEPT:
                self._render_meshes.popitem(last=False)
        return kept

    def _renderer(self) -> RenderWorker:
        """The refinement's own render thread (apart from the builds'), started at its first use."""
        with self._render_lock:
            if self._render_worker is None:
                self._render_worker = RenderWorker(self.settings.render_backend)
            return self._render_worker

    def close(self) -> None:
        """Stop the refinement's render thread, if one was started; idempotent."""
        with self._render_lock:
            worker, self._render_worker = self._render_worker, None
        if worker is not None:
            worker.close()

    def _search_key(self, answer: _Answer) -> tuple[float, float]:
        """What the box search compares between crops (``search_keeps``): the best template's score, or the
        best candidate's correspondence inliers, or its confidence (none ranks lowest), first and the score only
        between equal ones."""
        if self.settings.search_keeps == "inliers":
            inliers = answer.candidates[0].pair_inliers if answer.candidates else 0
            return float(inliers), answer.best_score
        if self.settings.search_keeps == "confidence":
            confidence = answer.candidates[0].confidence if answer.candidates else None
            return (-1.0 if confidence is None else float(confidence)), answer.best_score
        return answer.best_score, 0.0

    def _worth_searching(self, answer: _Answer) -> bool:
        """Whether to try the box search's next crop after ``answer`` (the best so far): its best candidate is not
        confident enough, or has no calibrated confidence."""
        if not answer.candidates:
            return True
        confidence = answer.candidates[0].confidence
        return confidence is None or confidence < self.settings.search_below_confidence

    def _answer(self, image: np.ndarray, crop_source: np.ndarray, box: np.ndarray, K: np.ndarray | None,
                index: BankIndex, top_k: int, object_ids: list[str] | None, timer: StageTimer,
                align_passes: int) -> _Answer:
        """Crop ``crop_source`` (a box in ``image``) → features → match → alignment passes → candidates.
        ``box`` is the given object box: the translation reads its size."""
        with timer("crop"):
            crop, crop_box = square_crop(image, crop_source, self.model.input_size, self.settings.crop_margin)
        with timer("features"):
            query = self.model.embed(crop[None])[0]
        with timer("match"):
            scored, matches = self._match(query, index, top_k, object_ids)
        shift_cells, scale, first_best = 0.0, 1.0, matches[0].score if matches else 0.0
        for _ in range(align_passes):
            # Re-crop where the best templates say the object is, then embed and match that crop afresh.
            with timer("align"):
                warp = self._best_warp(query, index, matches)
                if warp.scale == 1.0 and not warp.shift.any():  # already aligned: nothing to re-crop
                    break
                square = aligned_square(crop_box.x0, crop_box.y0, crop_box.side, self.model.grid, warp)
                shift_cells, scale = float(np.hypot(*warp.shift)), float(warp.scale)
                crop, crop_box = square_crop(image, square, self.model.input_size, 1.0)
                # The translation reads the box: its centre moves with the object, its size stays the given
                # box's, which measures the object's scale better than the warp's does (docs/results.md).
                box = np.array([*(crop_box.centre - box[2:] / 2), *box[2:]])
            with timer("features"):
                query = self.model.embed(crop[None])[0]
            with timer("match"):
                scored, matches = self._match(query, index, top_k, object_ids)
        with timer("pose"):
            R_align = ray_alignment_rotation(K, crop_box.centre) if K is not None else None
            candidates, rows = [], []
            for m in matches[:top_k]:
                entry = index.objects[m.object_slot]
                served = self._served.get(entry.object_id)
                if served is None:  # removed between matching and here
                    continue
                R_crop = self._refined_rotation(m, matches, served.templates)
                candidate = self._candidate(entry.object_id, served, m.template_index, m.score, box, K, R_align,
                                            R_crop)
                pool = self._object_pool(m, matches)[:self.settings.correspondence_templates]
                self._pose_from_correspondences(candidate, served.templates, pool, index, query, crop_box, K)
                candidates.append(candidate)
                rows.append(m.row)
        with timer("confidence"):
            align_gain = (matches[0].score - first_best) if matches else 0.0
            self._add_confidence(candidates, rows, scored, index, shift_cells, scale, align_gain, K is None)
        return _Answer(candidates, crop_box.centre, matches[0].score if matches else -np.inf)

    def _add_confidence(self, candidates: list[Candidate], rows: list[int], scored: ScoredTemplates,
                        index: BankIndex, shift_cells: float, scale: float, align_gain: float,
                        without_k: bool) -> None:
        """Fill each candidate's evidence (from every exact-scored template) and calibrated confidence;
        ``rows`` are the candidates' index rows, ``without_k`` whether the query came without intrinsics."""
        if not candidates:
            return
        objects = index.template_object[scored.rows]
        rotations = np.empty((len(scored.rows), 3, 3))
        coverage = index.mask_sizes[scored.rows] / index.grid[0]  # mask share of the grid
        for slot in np.unique(objects):
            entry = index.objects[slot]
            served = self._served.get(entry.object_id)
            if served is None:  # removed since the match: its rows vote with no rotation
                rotations[objects == slot] = np.nan
                continue
            rotations[objects == slot] = served.templates.R_m2c[scored.rows[objects == slot] - entry.start]
        for candidate, row in zip(candidates, rows):
            position = int(np.flatnonzero(scored.rows == row)[0])
            candidate.evidence = match_evidence(position, scored.scores, objects, rotations, coverage, shift_cells,
                                                scale, align_gain, candidate.pair_inliers, candidate.pairs,
                                                without_k)
            served = self._served.get(candidate.object_id)
            calibrator = self.calibrator
            if served is not None and served.templates.cell_points is None and self.calibrator_without_pairs:
                calibrator = self.calibrator_without_pairs
            if calibrator is not None:
                candidate.confidence = float(calibrator.probability(candidate.evidence))

    def _solve_pairs(self, templates: ServedTemplates, template_indices: list[int], start: int, index: BankIndex,
                     query: np.ndarray, crop_box: CropBox, camera: np.ndarray, R_guess: np.ndarray,
                     t_guess: np.ndarray, pairs_made: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
                     known_pose: bool = False) -> CorrespondencePose | None:
        """The pose solved from the cell pairs of these templates (of one object, its rows from ``start`` in
        ``index``) with ``query``: ``pose_from``'s solve, started from (R_guess, t_guess); with ``known_pose``
        the PnP's refinements alone, from that pose (``pnp_refine``: no RANSAC). ``pairs_made`` holds each
        template's (points, pixels, centres) pairs with this query once made, so a second solve on some of the
        same templates does not make them again."""
        s, grid = self.settings, self.model.grid
        flat_query = query.reshape(-1, query.shape[-1])
        if index.read_ahead:
            templates.will_read_points([t for t in template_indices if t not in pairs_made])
        for template in template_indices:
            if template in pairs_made:
                continue
            points = templates.points_of(template)
            assert points is not None  # the bank has cell points
            rows, locations = index.template_rows(start + template)
            known = np.isfinite(points).all(axis=1)
            lean = template_lean(rows, locations, grid)[known]
            pairs = cell_correspondences(rows[known], flat_query, grid, s.correspondence_min_cosine, lean)
            pairs_made[template] = (
                points[known][pairs.template_rows],
                grid_to_image(pairs.query_cells, crop_box.x0, crop_box.y0, crop_box.side, grid),
                grid_to_image(pairs.query_centres, crop_box.x0, crop_box.y0, crop_box.side, grid))
        matched, pixels, centres = (np.concatenate(part) for part in zip(*(pairs_made[t] for t in template_indices)))
        inlier_px = s.correspondence_inlier_cells * crop_box.side / grid[1]
        if s.pose_from == "translation":
            return translation_given_rotation(matched, pixels, camera, R_guess, inlier_px)
        if known_pose:
            return pnp_refine(matched, pixels, camera, R_guess, t_guess, inlier_px,
                              correct_depth=s.correspondence_depth_correction, prior_deg=s.correspondence_prior_deg,
                              spread_pixels=centres)
        return pnp_pose(matched, pixels, camera, R_guess, t_guess, inlier_px,
                        correct_depth=s.correspondence_depth_correction, prior_deg=s.correspondence_prior_deg,
                        spread_pixels=centres, ransac=s.correspondence_ransac)

    def _best_warp(self, query: np.ndarray, index: BankIndex, matches: list) -> Warp:
        """The warp that best aligns the best ``align_templates`` matches' masked descriptors with ``query``."""
        templates = []
        for m in matches[:self.settings.align_templates]:
            templates.append(index.template_rows(m.row))
        grid = warp_grid(self.settings.align_max_shift_cells, self.settings.align_max_scale)
        return best_warp(query, templates, grid, self.settings.match_threshold)[1]

    def route(self, query: np.ndarray, index: BankIndex) -> tuple[list[str] | None, int, tuple[int, int] | None]:
        """The objects the first stage passes (H, W, D) ``query`` on to (None: every object), and the cascade's
        probe depth and screen for them: ``routed_exact_probe`` and ``routed_screen_*`` among the many objects
        of a routed query, else ``exact_probe`` and no screen."""
        object_ids = self.router.route(query, index)
        s = self.settings
        if object_ids is None:
            return None, s.exact_probe, None
        screen = (s.routed_screen_probe, s.routed_screen_objects) if s.routed_screen_probe else None
        return object_ids, s.routed_exact_probe, screen

    def _match(self, query: np.ndarray, index: BankIndex, top_k: int, object_ids: list[str] | None,
               ) -> tuple[ScoredTemplates, list[Match]]:
        s = self.settings
        probe, screen = s.exact_probe, None
        if object_ids is None:
            object_ids, probe, screen = self.route(query, index)
        scored = score_templates(query, index, object_ids, s.match_threshold, s.shortlist, s.exact_per_object,
                                 s.exact_objects, probe, screen)
        return scored, top_matches(index, scored, max(top_k, s.refine_candidates))

    def _object_pool(self, m: Match, matches: list[Match]) -> list[Match]:
        """``m`` first, then the other matches of its object among the best ``refine_candidates``: the templates
        the refinement averages and the correspondence stage takes its pairs from."""
        return [m] + [other for other in matches[:self.settings.refine_candidates]
                      if other.object_slot == m.object_slot and other is not m]

    def _refined_rotation(self, m, matches: list, bank: ServedTemplates) -> np.ndarray:
        """Crop-frame rotation of match ``m``: its template's pose moved towards the poses of the other
        matched templates of its object (``geometry.refine_rotation``; the template's own pose if off)."""
        if self.settings.refine_candidates <= 1:
            return bank.R_m2c[m.template_index]
        pool = self._object_pool(m, matches)
        return refine_rotation(bank.R_m2c[[other.template_index for other in pool]],
                               np.array([other.score for other in pool]), 0, self.settings.refine_temperature,
                               self.settings.refine_radius_deg)

    def _candidate(self, object_id: str, served: _Served, template: int, score: float, box: np.ndarray,
                   K: np.ndarray | None, R_align: np.ndarray | None, R_crop: np.ndarray) -> Candidate:
        bank = served.templates
        translation = None
        if K is None or R_align is None:
            R, frame = R_crop, "crop"
        else:
            R, frame = R_align.T @ R_crop, "camera"
            template_box = bank.boxes[template].astype(np.float64)
            offset = template_box[:2] + template_box[2:] / 2 - np.asarray(bank.meta["principal_point"])
            translation = translation_from_boxes(K, box, template_box, bank.meta["focal_px"],
                                                 bank.meta["distance_mm"], offset)
        return Candidate(object_id, served.name, int(template), float(score), R, rotmat_to_quat(R), frame,
                         translation, np.zeros(0), None)

    def _pose_from_correspondences(self, candidate: Candidate, templates: ServedTemplates, pool: list[Match],
                                   index: BankIndex, query: np.ndarray, crop_box: CropBox, K: np.ndarray | None,
                                   ) -> None:
        """Solve ``candidate``'s pose from the cell correspondences of the ``pool`` templates (its own first,
        then more of its object's best matches: their points share the object's frame) with ``query`` (the
        features of ``crop_box``), where the bank has cell points.

        The solve's inliers always become the candidate's ``pair_inliers`` / ``pairs`` (confidence evidence:
        the calibration reads them whatever the pose is taken from). The pose itself is replaced (the
        translation for ``pose_from`` "translation", the whole pose for "pnp") with K, where enough pairs agree
        and the PnP turns no further than ``correspondence_max_turn_deg`` from the templates' pose. With "pnp"
        (and, without K, ``correspondence_without_k``), each of ``correspondence_rematch`` passes solves again on
        the pairs of the ``correspondence_rematch_templates`` templates nearest the pose solved (refined from it,
        no RANSAC), keeping that pose where no fewer pairs are inliers.

        Without K the solve runs in the crop's frame: a virtual camera looking through the crop centre, its
        focal length the template render's scaled by the ratio of crop to template square sides (the object then
        appears at the templates' distance); its rotation replaces the templates' only with
        ``correspondence_without_k``, and there is no translation."""
        s = self.settings
        if templates.cell_points is None:
            return
        with_k = K is not None and candidate.translation_mm is not None
        if K is not None and candidate.translation_mm is not None:  # with_k, spelled out for the type checker
            camera, t_guess = K, candidate.translation_mm
        else:
            focal = float(templates.meta["focal_px"]) * crop_box.side / templates.square_side(candidate.template_index)
            camera = np.array([[focal, 0.0, crop_box.centre[0]], [0.0, focal, crop_box.centre[1]], [0.0, 0.0, 1.0]])
            t_guess = np.array([0.0, 0.0, float(templates.meta["distance_mm"])])
        start = index.objects[pool[0].object_slot].start
        pairs_made: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        solved = self._solve_pairs(templates, [m.template_index for m in pool], start, index, query, crop_box,
                                   camera, candidate.R_m2c, t_guess, pairs_made)
        if solved is None or geodesic_deg(solved.R_m2c, candidate.R_m2c) > s.correspondence_max_turn_deg:
            return
        used = {m.template_index for m in pool}
        # without K only where the rotation solved will be the answer (correspondence_without_k)
        passes = s.correspondence_rematch if s.pose_from == "pnp" and (with_k or s.correspondence_without_k) else 0
        R_align = ray_alignment_rotation(camera, crop_box.centre) if passes else np.eye(3)
        for _ in range(passes):
            # The templates nearest the solved pose show the object most like the query: their pairs again.
            R_crop = R_align @ solved.R_m2c
            closeness = np.einsum("nij,ij->n", templates.R_m2c, R_crop)
            nearest = [int(t) for t in np.argsort(-closeness, kind="stable")[:s.correspondence_rematch_templates]]
            if set(nearest) == used:
                break
            used = set(nearest)
            again = self._solve_pairs(templates, nearest, start, index, query, crop_box, camera,
                                      solved.R_m2c, solved.t_m2c_mm, pairs_made, known_pose=True)
            if (again is None or again.inliers < solved.inliers
                    or geodesic_deg(again.R_m2c, candidate.R_m2c) > s.correspondence_max_turn_deg):
                break
            solved = again
        candidate.pair_inliers, candidate.pairs = solved.inliers, solved.pairs
        if s.pose_from == "box" or not (with_k or (s.pose_from == "pnp" and s.correspondence_without_k)):
            return
        candidate.R_m2c, candidate.quaternion = solved.R_m2c, rotmat_to_quat(solved.R_m2c)
        if with_k:
            candidate.translation_mm = solved.t_m2c_mm
        candidate.pose_source = "correspondences"
