"""The served objects in a whole frame, with no box from elsewhere (``POST /detect``).

The data path, top to bottom (``Detector.detect``):

1. **scales**: for each object size of ``object_sides`` (pixels of the frame, after a frame whose long side
   passes ``max_side`` is searched downscaled), the frame is resized so that such an object fills a crop as a
   template's object does, cut into the model's tiles and embedded (``frame.py``);
2. **cell heads**: each object's head (``heads.py``) gives every cell of each scale's map the probability that
   it shows the object;
3. **proposals**: the mean of that probability over every window of the object's size, per scale; per object,
   the best ``proposals_per_object`` windows over all scales that do not overlap (NMS at ``proposal_iou``);
4. **verification**: the pose engine answers each proposal as a box (its alignment pass recentres and rescales
   the crop), restricted to the proposal's object;
5. **the box**: the answering template's silhouette box, mapped into the frame through the crop the answer
   was read from (the templates are cut from their renders with the same margin);
6. **confidence**: the calibrated P(IoU ≥ 0.5 with an instance of that object) from the proposal, the pose
   answer and the proposal's rank (``confidence.py``); then NMS per object at ``detection_iou``.

One frame can hold several objects and several instances of one: every object gets its own proposals, and
each non-overlapping verified proposal is a detection."""

from __future__ import annotations

import threading
import time
import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.engine.detect.boxes import clip_box, nms
from service.engine.detect.confidence import DetectionCalibrator
from service.engine.detect.frame import frame_scale, stitch, tile_frame, window_boxes, window_means
from service.engine.detect.heads import (
    OTHER_CELLS,
    OTHER_OBJECTS,
    POSITIVES,
    PROCEDURAL_IMAGES,
    CellHead,
    fit_cell_head,
    procedural_backgrounds,
    sample_rows,
    stack_heads,
)
from service.engine.pose.candidate import Candidate
from service.errors import InvalidInput, ObjectNotFound
from service.threads import lower_thread_priority

WINDOWS_RANKED = 3000  # per object, the best-scored windows NMS picks the proposals from
FITS_PER_DETECTION = 8  # heads a detection fits itself at most; the others' objects wait for prefit's thread


@dataclass(frozen=True)
class DetectorConfig:
    """How the detector searches (the ``detect_*`` settings; service/config.py says what chooses them)."""

    object_sides: tuple[float, ...] = (60.0, 90.0, 135.0, 200.0)
    max_side: int = 640
    proposals_per_object: int = 6
    objects_verified: int = 16  # the objects whose best proposals score highest get their proposals verified
    window_share: float = 0.8
    proposal_iou: float = 0.3
    detection_iou: float = 0.5
    crop_margin: float = 1.1


@dataclass
class Detection:
    """One found object: its box [x, y, w, h] in the frame's pixels, the cell heads' proposal score, the
    evidence its confidence reads (``DETECTION_EVIDENCE``), the calibrated confidence (None: no calibration),
    and the pose engine's answer for it (``candidate``, read from the crop centred at ``crop_centre``)."""

    object_id: str
    object_name: str
    bbox: np.ndarray
    proposal: float
    evidence: np.ndarray
    confidence: float | None
    candidate: Candidate
    crop_centre: np.ndarray

    @property
    def rank_key(self) -> float:
        return self.proposal if self.confidence is None else self.confidence


@dataclass
class DetectionResult:
    """The detections, best first; the time of each stage (ms); how many proposals were verified; how many
    objects were searched (those with a head ready) and how many of them had their proposals verified."""

    detections: list[Detection]
    timing_ms: dict[str, float]
    proposals: int = 0
    objects_searched: int = 0
    objects_verified: int = 0


@dataclass
class _Heads:
    key: tuple  # the object and the other objects whose cells its head was fitted against
    head: CellHead


@dataclass
class Detector:
    """Holds the cell heads (fitted by ``prefit``'s thread when the served objects change, or by the first
    detection that needs them; refitted when the objects they were fitted against change) and the background
    cells; thread-safe."""

    config: DetectorConfig
    background: np.ndarray | None = None  # (N, D) unit rows; None: procedural clutter, embedded on first use
    calibrator: DetectionCalibrator | None = None
    _heads: dict[str, _Heads] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _generation: int = 0  # prefit's: a newer call stops an older one's thread

    # ------------------------------------------------------------------ the data path
    def detect(self, engine, image: np.ndarray, K: np.ndarray | None = None, object_ids: list[str] | None = None,
               max_detections: int = 10, min_confidence: float = 0.0) -> DetectionResult:
        """The served objects (or ``object_ids``) found in ``image`` ((H, W, 3) uint8 RGB), best first."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InvalidInput(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        if max_detections < 1:
            raise InvalidInput(f"max_detections must be >= 1, got {max_detections}")
        started = time.perf_counter()
        index = engine.index  # one snapshot: objects added or removed meanwhile are not half seen
        objects = list(object_ids) if object_ids is not None else [entry.object_id for entry in index.objects]
        unknown = [o for o in objects if o not in index.slot_of and o not in engine.object_ids]
        if unknown:
            raise ObjectNotFound(f"unknown object id(s): {', '.join(unknown)}")
        heads = self.heads(engine, [o for o in objects if o in index.slot_of], index, FITS_PER_DETECTION)
        heads_done = time.perf_counter()
        proposals = self.propose(engine, image, heads)
        # The verification costs a pose answer a proposal: with many objects, only those whose best window
        # scores highest are verified, so that a frame's time is bounded whatever the number served.
        best = {o: float(scores[0]) if len(scores) else -np.inf for o, (_, scores) in proposals.items()}
        kept = sorted(best, key=lambda o: -best[o])[:self.config.objects_verified]
        proposals = {o: proposals[o] for o in kept}
        proposed = time.perf_counter()
        detections = []
        for object_id, (boxes, scores) in proposals.items():
            try:
                found = [self.verify(engine, image, K, object_id, box, float(score), rank)
                         for rank, (box, score) in enumerate(zip(boxes, scores))]
            except ObjectNotFound:  # removed since the snapshot: it is not in the frame's answer
                continue
            keep = nms(np.array([d.bbox for d in found]).reshape(-1, 4), np.array([d.rank_key for d in found]),
                       self.config.detection_iou)
            detections += [found[i] for i in keep]
        detections = [d for d in detections if d.confidence is None or d.confidence >= min_confidence]
        detections.sort(key=lambda d: -d.rank_key)
        timing = {"heads": heads_done - started, "proposals": proposed - heads_done,
                  "verify": time.perf_counter() - proposed}
        return DetectionResult(detections[:max_detections], {k: round(v * 1e3, 3) for k, v in timing.items()},
                               sum(len(b) for b, _ in proposals.values()), len(heads), len(proposals))

    def propose(self, engine, image: np.ndarray, heads: dict[str, CellHead]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per object, its proposals' boxes (P, 4) in ``image``'s pixels and their scores (P,), best first."""
        model, s = engine.model, self.config
        if not heads:
            return {}
        shrink = min(1.0, s.max_side / max(image.shape[:2]))
        searched = image if shrink == 1.0 else _resized(image, shrink)
        boxes: dict[str, list[np.ndarray]] = {o: [] for o in heads}
        scores: dict[str, list[np.ndarray]] = {o: [] for o in heads}
        stacked = stack_heads(list(heads.values()))
        for side in s.object_sides:
            scale = frame_scale(side, model.input_size, model.grid[0], s.crop_margin, s.window_share)
            tiles, rows, cols = tile_frame(searched, scale.factor, model.input_size)
            cells = stitch(model.embed(tiles), rows, cols)
            means = window_means(stacked.probability(cells), scale.window_cells)  # every object's, one product
            windows = window_boxes(means.shape[:2], scale) / shrink
            for channel, object_id in enumerate(heads):
                boxes[object_id].append(windows)
                scores[object_id].append(means[..., channel].ravel())
        out = {}
        for object_id in heads:
            object_boxes, object_scores = np.concatenate(boxes[object_id]), np.concatenate(scores[object_id])
            ranked = np.argsort(-object_scores, kind="stable")[:WINDOWS_RANKED]
            keep = ranked[nms(object_boxes[ranked], object_scores[ranked], s.proposal_iou, s.proposals_per_object)]
            out[object_id] = (object_boxes[keep], object_scores[keep])
        return out

    def verify(self, engine, image: np.ndarray, K: np.ndarray | None, object_id: str, box: np.ndarray,
               proposal: float, rank: int) -> Detection:
        """The pose engine's answer for one proposal (cut to the image) as a detection."""
        height, width = image.shape[:2]
        box = clip_box(box, width, height)
        estimate = engine.estimate(image, bbox=box, K=K, object_ids=[object_id], top_k=1, box_search=False,
                                   refine=False)
        best = estimate.best
        template_box = np.asarray(engine.templates(object_id).boxes[best.template_index], np.float64)
        size = template_box[2:] / max(template_box[2:].max(), 1e-9) * (estimate.crop_side / self.config.crop_margin)
        bbox = clip_box(np.r_[estimate.crop_centre - size / 2, size], width, height)
        evidence = np.array([proposal, best.confidence or 0.0, best.score, rank], np.float64)  # DETECTION_EVIDENCE
        confidence = None if self.calibrator is None else float(self.calibrator.probability(evidence))
        return Detection(object_id, best.object_name, bbox, proposal, evidence, confidence, best,
                         estimate.crop_centre)

    # ------------------------------------------------------------------ the cell heads
    def heads(self, engine, object_ids: list[str], index=None, fit_at_most: int | None = None) -> dict[str, CellHead]:
        """Each object's head, fitted where missing or fitted against other objects than those served in
        ``index`` (None: the engine's current one). With ``fit_at_most``, at most that many are fitted here; past
        it a stale head is used as it is and an object without one is left out (``prefit``'s thread fits them)."""
        index = engine.index if index is None else index
        served = sorted(index.slot_of)
        out = {}
        fitted = 0
        with self._lock:
            for object_id in object_ids:
                others = tuple(o for o in served if o != object_id)[:OTHER_OBJECTS]
                key = (object_id, others, engine.model.hash)
                cached = self._heads.get(object_id)
                if cached is None or cached.key != key:
                    if fit_at_most is not None and fitted >= fit_at_most:
                        if cached is not None:  # fitted against other objects than now: still a head
                            out[object_id] = cached.head
                        continue
                    cached = _Heads(key, self._fit(engine, index, object_id, others))
                    fitted += 1
                    self._heads[object_id] = cached
                out[object_id] = cached.head
        return out

    def prefit(self, engine, nice: int = 0) -> None:
        """Fit, in a background thread, the head of every served object that has none or a stale one, one at a
        time (a detection meanwhile fits what it needs itself), so that the first /detect after start-up or a
        registration does not pay for them. A later call supersedes a running one. The thread runs ``nice``
        steps below the requests (a thousand objects take minutes)."""
        with self._lock:
            self._generation += 1
            generation = self._generation

        def fit_all() -> None:
            lower_thread_priority(nice)
            for object_id in engine.object_ids:
                if self._generation != generation:
                    return
                try:
                    self.heads(engine, [object_id])
                except ObjectNotFound:  # removed meanwhile
                    continue

        threading.Thread(target=fit_all, name="posebank-detect-heads", daemon=True).start()

    def forget(self, object_id: str) -> None:
        with self._lock:
            self._heads.pop(object_id, None)

    def _fit(self, engine, index, object_id: str, others: tuple[str, ...]) -> CellHead:
        if object_id not in index.slot_of:
            raise ObjectNotFound(f"object {object_id} is not served")
        seed = zlib.crc32(object_id.encode())
        positives = sample_rows(index.masked[index.slot_of[object_id]].codes, POSITIVES, seed)
        per_other = OTHER_CELLS // max(1, len(others))
        negatives = [self._background(engine)]
        negatives += [sample_rows(index.masked[index.slot_of[o]].codes, per_other, seed + i + 1)
                      for i, o in enumerate(others)]
        return fit_cell_head(positives, np.concatenate(negatives))

    def _background(self, engine) -> np.ndarray:
        if self.background is None:
            images = procedural_backgrounds(PROCEDURAL_IMAGES, engine.model.input_size)
            embedded = engine.model.embed(images)
            self.background = embedded.reshape(-1, embedded.shape[-1])
        return self.background


def _resized(image: np.ndarray, factor: float) -> np.ndarray:
    height, width = image.shape[:2]
    size = (max(1, int(round(width * factor))), max(1, int(round(height * factor))))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)

