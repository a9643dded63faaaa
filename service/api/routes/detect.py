"""POST /detect: the registered objects found in a whole frame (optional X-API-Key)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request

from service.api.deps import ApiKeyDep, PosesDep
from service.api.detect_request import DETECT_REQUEST_BODY, read_detect_request
from service.api.pose_response import pose_candidate
from service.api.routes.pose import discard_body, image_route_errors
from service.schemas import Detection, DetectResponse, ModelInfo
from service.usecases.pose import DetectAnswer

router = APIRouter(tags=["pose"])

_ERRORS = image_route_errors("invalid fields, or what the schema cannot say: an image that does not decode, K not "
                             "a pinhole matrix, min_confidence above 0 for a model without a detection calibration")


@router.post("/detect", response_model=DetectResponse, dependencies=[ApiKeyDep], responses=_ERRORS,
             summary="Every registered object found in a whole frame: boxes, poses and calibrated confidences",
             openapi_extra={"requestBody": DETECT_REQUEST_BODY, "security": [{}]})
async def detect_objects(poses: PosesDep, request: Request) -> DetectResponse:
    async with poses.admit(before_refusal=lambda: discard_body(request)):
        detect_request = await read_detect_request(request, poses.settings)
        return detect_response(await poses.detect_async(detect_request))


def detect_response(answer: DetectAnswer) -> DetectResponse:
    detections = []
    for d in answer.detections:
        pose = pose_candidate(d.candidate)
        detections.append(Detection(
            object_id=d.object_id, object_name=d.object_name,
            bbox=[round(float(v), 2) for v in np.asarray(d.bbox)], score=pose.score,
            proposal=round(float(d.proposal), 4),
            confidence=None if d.confidence is None else round(float(d.confidence), 4),
            rotation=pose.rotation, translation_mm=pose.translation_mm, pose_source=pose.pose_source,
            template_index=pose.template_index))
    return DetectResponse(detections=detections, min_confidence=answer.threshold, proposals=answer.proposals,
                          objects_searched=answer.objects_searched, objects_verified=answer.objects_verified,
                          model=ModelInfo(**answer.model), timing_ms=answer.timing_ms)
