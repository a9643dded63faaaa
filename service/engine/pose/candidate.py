"""A pose hypothesis as the pose stages fill it in: the template match, then the pose from correspondences, the
refinement and the confidence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
