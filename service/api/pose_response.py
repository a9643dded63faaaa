"""The body of a /pose answer, from what the pose use case found (``usecases.pose.PoseAnswer``)."""

from __future__ import annotations

import numpy as np

from service.pipeline import Candidate
from service.schemas import ModelInfo, PoseCandidate, PoseResponse, Refinement, Rotation
from service.usecases.pose import PoseAnswer


def pose_response(answer: PoseAnswer) -> PoseResponse:
    """candidates[0]'s fields are the answer's where it reached the threshold; otherwise every answer field is
    null (an explicit "no match") and the candidates are still listed."""
    candidates = [pose_candidate(c) for c in answer.candidates]
    fields = dict(candidates[0]) if answer.accepted else dict.fromkeys(PoseCandidate.model_fields)
    return PoseResponse(**fields, min_confidence=answer.threshold, boxes_tried=answer.boxes_tried,
                        candidates=candidates, model=ModelInfo(**answer.model), timing_ms=answer.timing_ms)


def pose_candidate(candidate: Candidate) -> PoseCandidate:
    R = np.asarray(candidate.R_m2c, dtype=np.float64)
    translation = candidate.translation_mm
    return PoseCandidate(
        object_id=candidate.object_id,
        object_name=candidate.object_name,
        score=float(candidate.score),
        confidence=None if candidate.confidence is None else round(float(candidate.confidence), 4),
        rotation=Rotation(matrix=R.tolist(), quaternion=np.asarray(candidate.quaternion, float).tolist(),
                          frame=candidate.frame),
        translation_mm=None if translation is None else np.asarray(translation, float).tolist(),
        pose_source=candidate.pose_source,
        template_index=int(candidate.template_index),
        refinement=None if candidate.refinement is None else Refinement(**candidate.refinement),
    )
