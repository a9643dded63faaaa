"""The pose from the matched templates' cell correspondences with the query (``correspondence``'s pairs and
PnP), orchestrated: which templates' pairs, the first solve, the re-solves on the templates nearest its pose, and
when the answer takes them."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from service.engine.geometry.crop import CropBox
from service.engine.geometry.rotations import geodesic_deg, ray_alignment_rotation, rotmat_to_quat
from service.engine.match.matching import BankIndex
from service.engine.match.served import ServedTemplates
from service.engine.pose.candidate import Candidate
from service.engine.pose.correspondence import (
    CorrespondencePose,
    cell_correspondences,
    grid_to_image,
    pnp_pose,
    pnp_refine,
    template_lean,
    translation_given_rotation,
)


class PairSettings(Protocol):
    """The settings the correspondence stage reads (``Settings`` fields of the same names), read-only."""

    @property
    def pose_from(self) -> str: ...

    @property
    def correspondence_min_cosine(self) -> float: ...

    @property
    def correspondence_inlier_cells(self) -> float: ...

    @property
    def correspondence_depth_correction(self) -> bool: ...

    @property
    def correspondence_max_turn_deg(self) -> float: ...

    @property
    def correspondence_prior_deg(self) -> float: ...

    @property
    def correspondence_ransac(self) -> str: ...

    @property
    def correspondence_without_k(self) -> bool: ...

    @property
    def correspondence_rematch(self) -> int: ...

    @property
    def correspondence_rematch_templates(self) -> int: ...


def solve_pairs(settings: PairSettings, grid: tuple[int, int], templates: ServedTemplates, template_indices: list[int],
                start: int, index: BankIndex, query: np.ndarray, crop_box: CropBox, camera: np.ndarray,
                R_guess: np.ndarray,
                t_guess: np.ndarray, pairs_made: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
                known_pose: bool = False) -> CorrespondencePose | None:
    """The pose solved from the cell pairs of these templates (of one object, its rows from ``start`` in
    ``index``) with ``query``: ``pose_from``'s solve, started from (R_guess, t_guess); with ``known_pose``
    the PnP's refinements alone, from that pose (``pnp_refine``: no RANSAC). ``pairs_made`` holds each
    template's (points, pixels, centres) pairs with this query once made, so a second solve on some of the
    same templates does not make them again."""
    s = settings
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



def pose_from_correspondences(settings: PairSettings, grid: tuple[int, int], candidate: Candidate,
                              templates: ServedTemplates, pool: list[int], start: int, index: BankIndex,
                              query: np.ndarray, crop_box: CropBox, K: np.ndarray | None) -> None:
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
    s = settings
    if templates.cell_points is None:
        return
    with_k = K is not None and candidate.translation_mm is not None
    if K is not None and candidate.translation_mm is not None:  # with_k, spelled out for the type checker
        camera, t_guess = K, candidate.translation_mm
    else:
        focal = float(templates.meta["focal_px"]) * crop_box.side / templates.square_side(candidate.template_index)
        camera = np.array([[focal, 0.0, crop_box.centre[0]], [0.0, focal, crop_box.centre[1]], [0.0, 0.0, 1.0]])
        t_guess = np.array([0.0, 0.0, float(templates.meta["distance_mm"])])
    pairs_made: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    solved = solve_pairs(s, grid, templates, pool, start, index, query, crop_box, camera, candidate.R_m2c, t_guess,
                         pairs_made)
    if solved is None or geodesic_deg(solved.R_m2c, candidate.R_m2c) > s.correspondence_max_turn_deg:
        return
    used = set(pool)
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
        again = solve_pairs(s, grid, templates, nearest, start, index, query, crop_box, camera, solved.R_m2c,
                            solved.t_m2c_mm, pairs_made, known_pose=True)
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
