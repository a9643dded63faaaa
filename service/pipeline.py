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
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar, cast

import numpy as np

from service.config import Settings
from service.engine.config import EngineConfig
from service.engine.detect.confidence import DetectionCalibrator
from service.engine.detect.detector import DetectionResult, Detector, DetectorConfig
from service.engine.detect.heads import load_background_cells
from service.engine.geometry.crop import mask_to_grid, search_boxes, square_crop, validate_box
from service.engine.geometry.rotations import (
    check_intrinsics,
    ray_alignment_rotation,
    refine_rotation,
    rotmat_to_quat,
    translation_from_boxes,
)
from service.engine.geometry.viewpoints import template_rotations
from service.engine.match.bank import CompactBank, TemplateBank, compact_bank
from service.engine.match.mapped import physical_memory_bytes
from service.engine.match.matching import (
    BankIndex,
    Match,
    PreparedBank,
    ScoredTemplates,
    score_templates,
    top_matches,
)
from service.engine.match.routing import ObjectRouter
from service.engine.match.served import ServedTemplates
from service.engine.pose.alignment import Warp, aligned_square, best_warp, warp_grid
from service.engine.pose.candidate import Candidate
from service.engine.pose.confidence import Calibrator, match_evidence
from service.engine.pose.correspondence import (
    lift_cells,
)
from service.engine.pose.pairs import pose_from_correspondences
from service.engine.pose.refinement import RefinementConfig
from service.engine.pose.refiner import Refiner
from service.engine.render.mesh import Mesh
from service.engine.render.renderer import RENDERER_VERSION
from service.engine.render.templates import TemplateSpec, iter_template_crops, render_setup
from service.errors import InvalidInput, ObjectNotFound
from service.inference.onnx_model import FeatureModel

logger = logging.getLogger(__name__)

__all__ = ["Candidate", "PoseEngine", "PoseEstimate", "ServedTemplates", "StageTimer", "prefetch_next"]

Progress = Callable[[str, float], None]
T = TypeVar("T")
RENDER_CHUNK_VIEWS = 16  # views rendered per call, so the first crops are embedded while the rest render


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
    """The candidates, best first; the time of each stage; the centre (u, v) and side of the square crop the
    answer was read from (the given box's square, or the alignment's re-crop), in the image's pixels; and how
    many of the box search's scaled boxes were tried."""

    candidates: list[Candidate]
    timing_ms: dict[str, float]
    crop_centre: np.ndarray
    boxes_tried: int = 1
    crop_side: float = 0.0

    @property
    def best(self) -> Candidate:
        return self.candidates[0]


@dataclass
class _Answer:
    """One crop's answer inside ``PoseEngine.estimate``: its candidates, the centre of the crop they were read
    from, and the best template's score (what the box search compares)."""

    candidates: list[Candidate]
    crop_centre: np.ndarray
    best_score: float
    crop_side: float = 0.0


@dataclass
class _Served:
    name: str
    templates: ServedTemplates
    prepared: PreparedBank  # views into the current index's arrays once it is built (no second copy)


class PoseEngine:
    """Holds the feature model and every served bank; thread-safe for concurrent ``estimate`` calls."""

    def __init__(self, model: FeatureModel, config: EngineConfig | Settings | None = None,
                 mesh_source: Callable[[str], Mesh | None] | None = None):
        """``config``: what the engine reads (``EngineConfig``; a ``Settings`` is reduced to it; None: the
        defaults, never the environment). ``mesh_source``: object id → the object's mesh (mm, centred, as its
        bank was rendered from), or None where it has none; the refinement renders it. None: no refinement."""
        self.model = model
        if config is None:
            config = EngineConfig.defaults()
        self.config = config if isinstance(config, EngineConfig) else EngineConfig.from_settings(config)
        self.refiner = Refiner(mesh_source, self.config.render_backend)
        self._lock = threading.Lock()
        self._served: dict[str, _Served] = {}
        self._order: list[str] = []
        self._index = BankIndex.build([])
        self.router = ObjectRouter(self.config.route_objects, self.config.route_candidates_per_object,
                                   self.model.grid, objects_max=self.config.route_objects_max,
                                   share=self.config.route_share)
        self.calibrator = Calibrator.from_manifest(model.manifest.get("confidence"))
        # banks without cell points (format 2) have no pair evidence: their answers use this one where the
        # manifest has it (fitted on the same answers without the pair evidence), else the main one
        self.calibrator_without_pairs = Calibrator.from_manifest(model.manifest.get("confidence_without_pairs"))
        c = self.config
        self.detector = Detector(
            DetectorConfig(tuple(c.detect_object_sides), c.detect_max_side, c.detect_proposals_per_object,
                           c.detect_objects_verified, crop_margin=c.crop_margin),
            load_background_cells(model.model_dir),
            DetectionCalibrator.from_manifest(model.manifest.get("detection_confidence")))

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
                self.refiner.forget(object_id)  # a new bank: its mesh may be new too
                self.detector.forget(object_id)  # and its head was fitted on the old bank's cells
                if object_id not in self._order:
                    self._order.append(object_id)
            self._rebuild_index()
            self.router.add([(object_id, entry.prepared.masked) for object_id, entry in served], self._index)
        self.detector.prefit(self, self.config.build_nice)

    def remove(self, object_id: str) -> None:
        with self._lock:
            if self._served.pop(object_id, None) is None:
                raise ObjectNotFound(f"object {object_id} is not served")
            self._order.remove(object_id)
            self.router.remove(object_id)
            self._rebuild_index()
            self.refiner.forget(object_id)
            self.detector.forget(object_id)
        self.detector.prefit(self, self.config.build_nice)  # the others' heads were fitted against its cells

    def _rebuild_index(self) -> None:
        # Readers take a reference to the old index, so swapping it in is atomic for them.
        entries = [(oid, self._served[oid].name, self._served[oid].prepared) for oid in self._order]
        # With the first stage routing, the coarse stage scores only the routed objects, in numpy: an ORT
        # session holding every object's coarse weights would go unused.
        int8_coarse = self.config.coarse_int8 and not self.router.routes(len(entries))
        index = BankIndex.build(entries, int8_coarse=int8_coarse, threads=self.config.ort_intra_threads)
        index.few_coarse_8bit = self.config.coarse_int8
        index.read_ahead = self.config.bank_read_ahead == "on" or (
            self.config.bank_read_ahead == "auto"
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
            descriptors.append(model.embed(crops.crops, self.config.embed_batch_size).astype(np.float16))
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
                ``render_refine`` is on.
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
        further_passes = self.config.align_passes if self.config.search_align_passes is None \
            else self.config.search_align_passes
        if box_search:
            crop_sources = search_boxes(box, self.config.search_scales, self.config.search_shifts)
        else:
            crop_sources = search_boxes(box, self.config.search_scales[:1], [])
        for crop_source in crop_sources:
            if answer is not None and not self._worth_searching(answer):
                break
            passes = self.config.align_passes if tried == 0 else further_passes
            hypothesis = self._answer(image, crop_source, box, K, index, top_k, object_ids, timer, passes)
            tried += 1
            if answer is None or self._search_key(hypothesis) > self._search_key(answer):
                answer = hypothesis
        assert answer is not None  # search_scales has at least one factor
        if refine or (refine is None and self.config.render_refine):
            with timer("refine"):
                self.refine(image, K, answer.candidates)
        return PoseEstimate(answer.candidates, timer.rounded(), answer.crop_centre, tried, float(answer.crop_side))

    # ---------------------------------------------------------------- detection
    def detect(self, image: np.ndarray, K: np.ndarray | None = None, object_ids: list[str] | None = None,
               max_detections: int = 10, min_confidence: float = 0.0) -> DetectionResult:
        """The served objects (or ``object_ids``) found in the whole of ``image``, each verified by ``estimate``
        (``engine.detect.detector``); best first."""
        return self.detector.detect(self, image, K, object_ids, max_detections, min_confidence)

    # ---------------------------------------------------------------- refinement
    def refinement_config(self) -> RefinementConfig:
        s = self.config
        return RefinementConfig(passes=s.render_refine_passes, size=s.render_refine_size,
                                margin=s.render_refine_margin, pixel_step=s.render_refine_pixel_step,
                                inlier_px=s.render_refine_inlier_px)

    def refine(self, image: np.ndarray, K: np.ndarray | None, candidates: list[Candidate],
               config: RefinementConfig | None = None) -> None:
        """Refine the first ``render_refine_hypotheses`` candidates of the best one's object by render-and-compare
        (``engine.pose.refiner.Refiner``), in place. A tracker can pass a previous frame's pose as a candidate."""
        self.refiner.refine(image, K, candidates, config or self.refinement_config(),
                            self.config.render_refine_hypotheses)

    def close(self) -> None:
        """Stop the refinement's render thread, if one was started; idempotent."""
        self.refiner.close()

    def _search_key(self, answer: _Answer) -> tuple[float, float]:
        """What the box search compares between crops (``search_keeps``): the best template's score, or the
        best candidate's correspondence inliers, or its confidence (none ranks lowest), first and the score only
        between equal ones."""
        if self.config.search_keeps == "inliers":
            inliers = answer.candidates[0].pair_inliers if answer.candidates else 0
            return float(inliers), answer.best_score
        if self.config.search_keeps == "confidence":
            confidence = answer.candidates[0].confidence if answer.candidates else None
            return (-1.0 if confidence is None else float(confidence)), answer.best_score
        return answer.best_score, 0.0

    def _worth_searching(self, answer: _Answer) -> bool:
        """Whether to try the box search's next crop after ``answer`` (the best so far): its best candidate is not
        confident enough, or has no calibrated confidence."""
        if not answer.candidates:
            return True
        confidence = answer.candidates[0].confidence
        return confidence is None or confidence < self.config.search_below_confidence

    def _answer(self, image: np.ndarray, crop_source: np.ndarray, box: np.ndarray, K: np.ndarray | None,
                index: BankIndex, top_k: int, object_ids: list[str] | None, timer: StageTimer,
                align_passes: int) -> _Answer:
        """Crop ``crop_source`` (a box in ``image``) → features → match → alignment passes → candidates.
        ``box`` is the given object box: the translation reads its size."""
        with timer("crop"):
            crop, crop_box = square_crop(image, crop_source, self.model.input_size, self.config.crop_margin)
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
                pool = self._object_pool(m, matches)[:self.config.correspondence_templates]
                pose_from_correspondences(self.config, self.model.grid, candidate, served.templates,
                                          [p.template_index for p in pool], index.objects[m.object_slot].start,
                                          index, query, crop_box, K)
                candidates.append(candidate)
                rows.append(m.row)
        with timer("confidence"):
            align_gain = (matches[0].score - first_best) if matches else 0.0
            self._add_confidence(candidates, rows, scored, index, shift_cells, scale, align_gain, K is None)
        return _Answer(candidates, crop_box.centre, matches[0].score if matches else -np.inf, float(crop_box.side))

    def _add_confidence(self, candidates: list[Candidate], rows: list[int], scored: ScoredTemplates,
                        index: BankIndex, shift_cells: float, scale: float, align_gain: float,
                        without_k: bool) -> None:
        """Fill each candidate's evidence (from every exact-scored template) and calibrated confidence;
        ``rows`` are the candidates' index rows, ``without_k`` whether the query came without intrinsics."""
        if not candidates:
            return
        objects = index.template_object[scored.rows]
        rotations = np.empty((len(scored.rows), 3, 3))
        coverage = index.mask_sizes[scored.rows] / index.dense_shape[0]  # mask share of the grid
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

    def _best_warp(self, query: np.ndarray, index: BankIndex, matches: list) -> Warp:
        """The warp that best aligns the best ``align_templates`` matches' masked descriptors with ``query``."""
        templates = []
        for m in matches[:self.config.align_templates]:
            templates.append(index.template_rows(m.row))
        grid = warp_grid(self.config.align_max_shift_cells, self.config.align_max_scale)
        return best_warp(query, templates, grid, self.config.match_threshold)[1]

    def route(self, query: np.ndarray, index: BankIndex) -> tuple[list[str] | None, int, tuple[int, int] | None]:
        """The objects the first stage passes (H, W, D) ``query`` on to (None: every object), and the cascade's
        probe depth and screen for them: ``routed_exact_probe`` and ``routed_screen_*`` among the many objects
        of a routed query, else ``exact_probe`` and no screen."""
        object_ids = self.router.route(query, index)
        s = self.config
        if object_ids is None:
            return None, s.exact_probe, None
        screen = (s.routed_screen_probe, s.routed_screen_objects) if s.routed_screen_probe else None
        return object_ids, s.routed_exact_probe, screen

    def _match(self, query: np.ndarray, index: BankIndex, top_k: int, object_ids: list[str] | None,
               ) -> tuple[ScoredTemplates, list[Match]]:
        s = self.config
        probe, screen = s.exact_probe, None
        if object_ids is None:
            object_ids, probe, screen = self.route(query, index)
        scored = score_templates(query, index, object_ids, s.match_threshold, s.shortlist, s.exact_per_object,
                                 s.exact_objects, probe, screen)
        return scored, top_matches(index, scored, max(top_k, s.refine_candidates))

    def _object_pool(self, m: Match, matches: list[Match]) -> list[Match]:
        """``m`` first, then the other matches of its object among the best ``refine_candidates``: the templates
        the refinement averages and the correspondence stage takes its pairs from."""
        return [m] + [other for other in matches[:self.config.refine_candidates]
                      if other.object_slot == m.object_slot and other is not m]

    def _refined_rotation(self, m, matches: list, bank: ServedTemplates) -> np.ndarray:
        """Crop-frame rotation of match ``m``: its template's pose moved towards the poses of the other
        matched templates of its object (``geometry.refine_rotation``; the template's own pose if off)."""
        if self.config.refine_candidates <= 1:
            return bank.R_m2c[m.template_index]
        pool = self._object_pool(m, matches)
        return refine_rotation(bank.R_m2c[[other.template_index for other in pool]],
                               np.array([other.score for other in pool]), 0, self.config.refine_temperature,
                               self.config.refine_radius_deg)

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
