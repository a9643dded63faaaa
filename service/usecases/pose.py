"""The pose use-case: admit a request (bounded), check the object ids, parse every input once, estimate on
the bounded pose thread pool, and answer with the response model.

    image bytes + bbox/K/mask/object_ids/top_k  →  inputs.parse_*  →  PoseEngine.estimate  →  PoseResponse
"""

from __future__ import annotations

import functools
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass

import anyio
import anyio.to_thread
import numpy as np

from service.config import Settings
from service.engine.detect.detector import Detection
from service.errors import InvalidInput, NoObjects, NotReady, ObjectNotFound, ObjectNotReady, Overloaded
from service.metrics import Metrics
from service.pipeline import Candidate
from service.store.files import is_object_id
from service.store.repository import Repository
from service.usecases import inputs


@dataclass(frozen=True)
class PoseRequest:
    """A /pose request as the HTTP layer read it: raw bytes and the fields as sent (parsed here, once)."""

    image_bytes: bytes
    bbox: object
    K: object
    mask_bytes: bytes | None
    object_ids: list[str] | None
    top_k: int
    min_confidence: float | None = None  # None: the server's setting
    box_search: bool = True  # False: the box as given only (PoseEngine.estimate)
    refine: bool | None = None  # None: the server's render_refine decides (PoseEngine.estimate)


@dataclass(frozen=True)
class DetectRequest:
    """A /detect request as the HTTP layer read it (parsed here, once)."""

    image_bytes: bytes
    K: object
    object_ids: list[str] | None
    max_detections: int = inputs.DEFAULT_DETECTIONS
    min_confidence: float | None = None  # None: the server's detect_min_confidence


@dataclass
class DetectAnswer:
    """What the detection use case found: the detections (best first), the threshold applied, the windows
    verified, the model and the time of each stage in ms."""

    detections: list[Detection]
    threshold: float
    proposals: int
    model: dict[str, str]
    timing_ms: dict[str, float]
    objects_searched: int = 0
    objects_verified: int = 0


@dataclass
class PoseAnswer:
    """What the pose use case found: the engine's candidates (best first), whether the best reached
    ``threshold`` (else the answer is "no match", the candidates still listed), the box search's crops, the
    model, and the time of each stage in ms (decoding and the total included). ``api`` turns it into the body."""

    candidates: list[Candidate]
    accepted: bool
    threshold: float
    boxes_tried: int
    model: dict[str, str]
    timing_ms: dict[str, float]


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


class PoseService:
    """``is_ready`` answers (ready, reason) for the served banks; the engine is the running PoseEngine."""

    def __init__(self, *, settings: Settings, engine, repository: Repository, metrics: Metrics, is_ready):
        self.settings = settings
        self.engine = engine
        self.repository = repository
        self.metrics = metrics
        self.admission = PoseAdmission(settings.max_pending_pose)
        self._is_ready = is_ready
        self._limiter: anyio.CapacityLimiter | None = None  # made on the event loop, first request

    @asynccontextmanager
    async def admit(self, before_refusal=None):
        """Bounded admission: the (limit+1)-th concurrent request gets 503 + Retry-After now.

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

    async def estimate_async(self, request: PoseRequest) -> PoseAnswer:
        """Cheap id checks on the event loop, then decode + estimate on the bounded pose thread pool."""
        self.check_object_ids(request.object_ids)
        if self._limiter is None:
            self._limiter = anyio.CapacityLimiter(self.settings.pose_threads)
        return await anyio.to_thread.run_sync(functools.partial(self.estimate, request), limiter=self._limiter)

    async def detect_async(self, request: DetectRequest) -> DetectAnswer:
        """``estimate_async`` for /detect: the same checks, thread pool and admission."""
        self.check_object_ids(request.object_ids)
        if self._limiter is None:
            self._limiter = anyio.CapacityLimiter(self.settings.pose_threads)
        return await anyio.to_thread.run_sync(functools.partial(self.detect, request), limiter=self._limiter)

    def detect(self, request: DetectRequest) -> DetectAnswer:
        """Decode and parse the inputs, detect, answer. CPU-bound: called in a worker thread."""
        threshold = self.detect_min_confidence(request.min_confidence)
        t0 = time.perf_counter()
        image = inputs.decode_image(request.image_bytes, max_pixels=self.settings.max_image_pixels)
        K = None if request.K is None else inputs.parse_intrinsics(request.K)
        timing = {"decode": round((time.perf_counter() - t0) * 1000, 3)}
        found = self.engine.detect(image, K=K, object_ids=request.object_ids,
                                   max_detections=request.max_detections, min_confidence=threshold)
        timing.update({k: float(v) for k, v in found.timing_ms.items()})
        timing["total"] = round((time.perf_counter() - t0) * 1000, 3)
        for stage, ms in timing.items():
            self.metrics.pose_stage.labels(stage=f"detect_{stage}").observe(ms / 1000)
        return DetectAnswer(found.detections, threshold, found.proposals, dict(self.engine.model_info), timing,
                            found.objects_searched, found.objects_verified)

    def detect_min_confidence(self, requested: float | None) -> float:
        """``min_confidence`` for /detect: the request's, else the setting; 0 (and a request above 0 refused)
        for a model without a detection calibration."""
        if self.engine.detector.calibrator is None:
            if requested:
                raise InvalidInput(f"min_confidence {requested:g} needs a model with a detection calibration; "
                                   f"{self.engine.model_info['name']} has none")
            return 0.0
        return self.settings.detect_min_confidence if requested is None else requested

    def check_object_ids(self, object_ids: list[str] | None) -> None:
        """Before any decoding: 503 while loading, 409 when nothing is served, 404 unknown id, 409 known but
        not ready."""
        ready, reason = self._is_ready()
        if not ready:
            raise NotReady(reason or "not ready")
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

    def min_confidence(self, requested: float | None) -> float:
        """The threshold to apply: the request's, else the setting; 0 for a model without a calibration (where
        a request asking for more is refused: the answer could not honour it)."""
        if self.engine.calibrator is None:
            if requested:
                raise InvalidInput(f"min_confidence {requested:g} needs a model with a confidence calibration; "
                                   f"{self.engine.model_info['name']} has none")
            return 0.0
        return self.settings.min_confidence if requested is None else requested

    def estimate(self, request: PoseRequest) -> PoseAnswer:
        """Decode and parse the inputs, estimate, answer. CPU-bound: called in a worker thread."""
        threshold = self.min_confidence(request.min_confidence)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        image = inputs.decode_image(request.image_bytes, max_pixels=self.settings.max_image_pixels)
        height, width = image.shape[:2]
        box = None if request.bbox is None else inputs.parse_bbox(request.bbox, image_size=(width, height))
        K = None if request.K is None else inputs.parse_intrinsics(request.K)
        mask = None
        if request.mask_bytes is not None:
            mask = inputs.decode_mask(request.mask_bytes, image_shape=(height, width),
                                      max_pixels=self.settings.max_image_pixels)
        timing["decode"] = round((time.perf_counter() - t0) * 1000, 3)
        if box is None and self.settings.pose_without_bbox == "detect" and \
                min(height, width) >= self.settings.detect_min_frame_side:
            box, detect_ms = self.box_from_detection(image if mask is None else image * mask[..., None], K,
                                                     request.object_ids)
            timing["detect"] = detect_ms
        estimate = self.engine.estimate(image, bbox=box, K=K, mask=mask, object_ids=request.object_ids,
                                        top_k=request.top_k, box_search=request.box_search, refine=request.refine)
        timing.update({k: float(v) for k, v in estimate.timing_ms.items()})
        timing["total"] = round((time.perf_counter() - t0) * 1000, 3)
        for stage, ms in timing.items():
            self.metrics.pose_stage.labels(stage=stage).observe(ms / 1000)
        if not estimate.candidates:
            raise NoObjects("no candidate matched")
        best = estimate.candidates[0]
        accepted = threshold <= 0 or (best.confidence is not None and best.confidence >= threshold)
        return PoseAnswer(estimate.candidates, accepted, threshold, estimate.boxes_tried, dict(self.engine.model_info),
                          timing)

    def box_from_detection(self, image, K, object_ids: list[str] | None) -> tuple[np.ndarray | None, float]:
        """/pose without a box: the box of the best of /detect's detections, or None (the whole image) where
        the whole image's own answer is at least as confident; ranked by the pose engine's confidence at each
        (a crop posted whole keeps its old answer). Returns (box, the milliseconds it took)."""
        started = time.perf_counter()
        found = self.engine.detect(image, K=K, object_ids=object_ids, max_detections=3)
        box: np.ndarray | None = None
        if found.detections:
            whole = self.engine.estimate(image, K=K, object_ids=object_ids, box_search=False, refine=False).best
            best = max(found.detections, key=lambda d: _confidence(d.candidate))
            if _confidence(best.candidate) > _confidence(whole):
                box = best.bbox
        return box, round((time.perf_counter() - started) * 1000, 3)


def _confidence(candidate: Candidate) -> float:
    return -1.0 if candidate.confidence is None else float(candidate.confidence)
