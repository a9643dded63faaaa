"""End-to-end engine tests: real renders, the real untrained backbone, matching, pose and translation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.config import Settings
from service.engine.geometry.crop import mask_bbox
from service.engine.geometry.rotations import (
    geodesic_deg,
    look_at_R_m2c,
    quat_to_rotmat,
    ray_alignment_rotation,
    rot_z_deg,
)
from service.engine.match.bank import load_bank, save_bank
from service.engine.pose import pairs as pairs_module
from service.engine.pose.confidence import EVIDENCE
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker
from service.engine.render.templates import TemplateSpec
from service.errors import BankMismatch, InvalidInput, NoObjects, ObjectNotFound
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine

REPO = Path(__file__).resolve().parents[2]
LMO = REPO.parent / "shared" / "data" / "lmo_bop"
MODEL_DIR = REPO / "models" / "effnet-lite0-none"
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
SPEC = TemplateSpec(views="upper-1", inplane_step_deg=30)  # 71 views x 12 = 852 templates


@pytest.fixture(scope="module")
def worker():
    w = RenderWorker(backend="egl")
    yield w
    w.close()


@pytest.fixture(scope="module")
def driller():
    return load_mesh(LMO / "models" / "obj_000008.ply", name="driller")


@pytest.fixture(scope="module")
def engine(worker, driller):
    model = FeatureModel.load(MODEL_DIR)
    eng = PoseEngine(model, Settings(shortlist=256))
    bank, previews = eng.build_bank(driller, SPEC, worker, keep_previews=True)
    eng.add_bank("driller", "driller", bank)
    eng.previews = previews
    eng.built_bank = bank  # the engine keeps only its poses and prepared descriptors
    return eng


def render_query(worker, mesh, R_m2c, t_mm, size=(640, 480), background: int = 0):
    result = worker.render_views(mesh, R_m2c[None], t_mm, K_LM, size[0], size[1])[0]
    rgb = np.where(result.mask[..., None], result.rgb, np.uint8(background))
    return rgb, result.mask


def template_queries(worker, mesh, bank, rng, count: int = 6, background: int = 0):
    """``count`` renders that each show one of ``bank``'s templates exactly (its crop-frame pose, off-axis
    corrected) at a random position 700–1000 mm away, on a uniform ``background`` grey: (R_true, t, rgb, mask)
    each."""
    for template in rng.choice(len(bank), size=count, replace=False):
        t = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(700, 1000)])
        uv = (K_LM @ t)[:2] / t[2]
        R_true = ray_alignment_rotation(K_LM, uv).T @ bank.R_m2c[template]
        rgb, mask = render_query(worker, mesh, R_true, t, background=background)
        yield R_true, t, rgb, mask


def upper_view_rotation(rng, min_elevation_deg=15.0):
    """A random rotation whose camera sits in the upper hemisphere (what upper-* templates cover)."""
    while True:
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        if np.rad2deg(np.arcsin(direction[2])) > min_elevation_deg:
            break
    return rot_z_deg(rng.uniform(0, 360)) @ look_at_R_m2c(direction[None])[0]


def test_bank_shapes_and_progress(engine, driller, worker):
    bank = engine.built_bank
    assert len(bank) == 71 * 12
    assert bank.descriptors.shape[1:3] == engine.model.grid
    assert bank.masks.any(axis=(1, 2)).all(), "every template needs a non-empty matching mask"
    assert np.allclose(np.linalg.det(bank.R_m2c), 1.0)
    assert engine.index.coarse_gemv is not None, "the default coarse stage runs on 8-bit weights"
    assert engine.previews.shape == (71, 224, 224, 3)
    stages = []
    small = TemplateSpec(views="upper-0", inplane_step_deg=180)
    engine.build_bank(driller, small, worker, progress=lambda stage, f: stages.append((stage, f)))
    assert stages[0][0] == "rendering" and stages[-1] == ("embedding", 1.0)
    fractions = [f for s, f in stages if s == "embedding"]
    assert fractions == sorted(fractions)


def test_bank_built_in_render_chunks_is_the_same(engine, driller, worker, monkeypatch):
    """Views are rendered a chunk ahead of the embedding: chunk boundaries change nothing in the bank, and
    progress reports rendering once, then embedding after every view, rising to 1."""
    import service.pipeline as pipeline_module

    small = TemplateSpec(views="upper-0", inplane_step_deg=120)
    whole, _ = engine.build_bank(driller, small, worker)
    assert len(whole.R_m2c) // 3 > 4, "needs more views than the chunks below"
    monkeypatch.setattr(pipeline_module, "RENDER_CHUNK_VIEWS", 2)
    stages = []
    chunked, _ = engine.build_bank(driller, small, worker, progress=lambda stage, f: stages.append((stage, f)))
    for name in ("descriptors", "masks", "R_m2c", "view_index", "inplane_deg", "boxes"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name))
    views = len(set(whole.view_index.tolist()))
    assert stages == [("rendering", 0.0)] + [("embedding", (v + 1) / views) for v in range(views)]


def test_held_out_poses_are_recovered(engine, worker, driller):
    """Renders at random poses that are not templates, off the optical axis, with K: rotation in the camera frame."""
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(10):
        R = upper_view_rotation(rng)
        t = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(700, 1000)])
        rgb, mask = render_query(worker, driller, R, t)
        estimate = engine.estimate(rgb, bbox=mask_bbox(mask), K=K_LM)
        best = estimate.best
        assert best.frame == "camera"
        assert np.allclose(best.R_m2c @ best.R_m2c.T, np.eye(3), atol=1e-6)
        assert np.isclose(np.linalg.det(best.R_m2c), 1.0)
        assert np.allclose(quat_to_rotmat(best.quaternion), best.R_m2c, atol=1e-6)
        errors.append(geodesic_deg(best.R_m2c, R))
    errors = np.array(errors)
    # The template grid alone allows up to ~20 deg (upper-1, 30 deg in-plane); untrained features on clean renders.
    assert np.mean(errors < 20) >= 0.8, errors.round(1)
    assert np.median(errors) < 15, errors.round(1)


def test_refinement_moves_poses_between_templates_and_can_be_switched_off(engine, worker, driller):
    """Held-out poses, the pose from the templates (``pose_from`` box): with refinement off the answer is the best
    template's pose exactly; with it on (the default) the answer moves off the template grid and, over these
    poses, closer to the truth."""
    rng = np.random.default_rng(11)
    queries = []
    for _ in range(12):
        R = upper_view_rotation(rng)
        rgb, mask = render_query(worker, driller, R, np.array([0.0, 0.0, rng.uniform(700, 1000)]))
        queries.append((R, rgb, mask))
    bank = engine.built_bank
    default = engine.config
    assert default.refine_candidates > 1
    errors = {}
    try:
        for refine in (0, default.refine_candidates):
            engine.config = default.model_copy(update={"refine_candidates": refine, "pose_from": "box"})
            errors[refine] = []
            for R, rgb, mask in queries:
                estimate = engine.estimate(rgb, bbox=mask_bbox(mask), K=K_LM)
                best = estimate.best
                assert best.evidence[EVIDENCE.index("without_k")] == 0.0
                R_align = ray_alignment_rotation(K_LM, estimate.crop_centre)  # the crop it answered from
                R_template = R_align.T @ bank.R_m2c[best.template_index]
                off_grid = float(geodesic_deg(best.R_m2c, R_template))
                assert (off_grid < 1e-3) if refine == 0 else (off_grid < default.refine_radius_deg), (refine, off_grid)
                errors[refine].append(float(geodesic_deg(best.R_m2c, R)))
    finally:
        engine.config = default
    # More candidates than the refinement pool: the ones ranked below it are refined against the pool.
    R, rgb, mask = queries[0]
    many = engine.estimate(rgb, bbox=mask_bbox(mask), K=K_LM, top_k=default.refine_candidates + 5).candidates
    assert len(many) == default.refine_candidates + 5
    assert all(np.isclose(np.linalg.det(c.R_m2c), 1.0) for c in many)
    plain, refined = np.array(errors[0]), np.array(errors[default.refine_candidates])
    assert np.mean(refined) < np.mean(plain), (plain.round(1), refined.round(1))
    assert not np.allclose(plain, refined)


def test_off_axis_correction_and_translation(engine, worker, driller):
    """A query that shows exactly template n in its crop frame: the templates' pose (``pose_from`` box) is
    R_align^T R_n with t within 2 % (the box is exact here); the pose from correspondences is within 12° and 4 %
    (it reads cell-sized pairs, and no box)."""
    bank = engine.built_bank
    default = engine.config
    rng = np.random.default_rng(3)
    try:
        for template in rng.choice(len(bank), size=4, replace=False):
            t = np.array([rng.uniform(-200, 200), rng.uniform(-120, 120), rng.uniform(600, 1100)])
            uv = (K_LM @ t)[:2] / t[2]
            R_true = ray_alignment_rotation(K_LM, uv).T @ bank.R_m2c[template]
            rgb, mask = render_query(worker, driller, R_true, t)
            for pose_from, ransac, tolerance in (("box", "guided", 0.02), ("pnp", "guided", 0.04),
                                                 ("pnp", "opencv", 0.04)):
                engine.config = default.model_copy(update={"pose_from": pose_from, "correspondence_ransac": ransac})
                best = engine.estimate(rgb, bbox=mask_bbox(mask), K=K_LM, top_k=3).best
                assert geodesic_deg(best.R_m2c, R_true) < 12
                assert best.translation_mm is not None
                assert abs(best.translation_mm[2] - t[2]) < tolerance * t[2], (pose_from, ransac, best.translation_mm, t)
                assert np.linalg.norm(best.translation_mm[:2] - t[:2]) < tolerance * t[2]
    finally:
        engine.config = default


def test_crop_without_K_is_in_crop_frame(engine, worker, driller):
    R = engine.built_bank.R_m2c[100]
    rgb, mask = render_query(worker, driller, R, np.array([0.0, 0.0, 800.0]))
    box = mask_bbox(mask).astype(int)
    crop = rgb[box[1] - 20 : box[1] + box[3] + 20, box[0] - 20 : box[0] + box[2] + 20]
    estimate = engine.estimate(crop, top_k=5)
    assert estimate.best.frame == "crop" and estimate.best.translation_mm is None
    assert len(estimate.candidates) == 5
    assert [c.score for c in estimate.candidates] == sorted((c.score for c in estimate.candidates), reverse=True)
    assert geodesic_deg(estimate.best.R_m2c, R) < 12
    assert set(estimate.timing_ms) >= {"crop", "features", "match"}


def test_pose_from_correspondences_without_K_solves_the_rotation_in_the_crop_frame(engine, worker, driller):
    """A crop with no K (``correspondence_without_k``, on by default): the PnP runs in a virtual camera through
    the crop centre and answers a rotation (no translation) closer to the truth than the templates' pose, over
    held-out renders seen off the template grid; off, the answer is the templates' pose."""
    rng = np.random.default_rng(21)
    default = engine.config
    errors: dict[str, list] = {"box": [], "pnp": []}
    try:
        for _ in range(6):
            R = upper_view_rotation(rng)
            rgb, mask = render_query(worker, driller, R, np.array([0.0, 0.0, rng.uniform(700, 1000)]))
            x, y, w, h = mask_bbox(mask).astype(int)
            pad = int(0.1 * max(w, h))
            crop = np.ascontiguousarray(rgb[max(y - pad, 0):y + h + pad, max(x - pad, 0):x + w + pad])
            for pose_from in errors:
                engine.config = default.model_copy(update={"pose_from": pose_from, "correspondence_without_k": True})
                best = engine.estimate(crop).best
                assert best.frame == "crop" and best.translation_mm is None
                assert best.pose_source == ("templates" if pose_from == "box" else "correspondences")
                assert best.pairs > 0  # the correspondence evidence is read either way
                assert best.evidence[EVIDENCE.index("without_k")] == 1.0  # the calibration knows the path
                errors[pose_from].append(float(geodesic_deg(best.R_m2c, R)))
            engine.config = default.model_copy(update={"correspondence_without_k": False})
            assert engine.estimate(crop).best.pose_source == "templates"
    finally:
        engine.config = default
    solved, templates = np.array(errors["pnp"]), np.array(errors["box"])
    assert np.sum(solved < 15) >= np.sum(templates < 15), (solved, templates)
    assert np.median(solved) < np.median(templates), (solved, templates)


def test_restriction_and_errors(engine):
    image = np.zeros((100, 100, 3), np.uint8)
    with pytest.raises(ObjectNotFound):
        engine.estimate(image, object_ids=["nope"])
    with pytest.raises(InvalidInput):
        engine.estimate(image, bbox=[10, 10, 0, 5])
    with pytest.raises(InvalidInput):
        engine.estimate(image, bbox=[500, 500, 10, 10])
    with pytest.raises(InvalidInput):
        engine.estimate(image, K=[[1, 0, 0], [0, 1, 0], [0, 0, 0]])
    with pytest.raises(InvalidInput):
        engine.estimate(image.astype(np.float32))
    empty = PoseEngine(engine.model, engine.config)
    with pytest.raises(NoObjects):
        empty.estimate(image)


def test_bank_round_trip_serves_the_same_answer(engine, worker, driller, tmp_path):
    bank = engine.built_bank
    save_bank(tmp_path / "bank.npz", bank)
    reloaded = load_bank(tmp_path / "bank.npz", expected_model_hash=engine.model.hash)
    other = PoseEngine(engine.model, engine.config)
    other.add_bank("driller", "driller", reloaded)
    served = other.templates("driller")
    assert len(served) == len(reloaded) and served.R_m2c is reloaded.R_m2c and served.boxes is reloaded.boxes
    rgb, mask = render_query(worker, driller, bank.R_m2c[42], np.array([30.0, -20.0, 900.0]))
    a = engine.estimate(rgb, bbox=mask_bbox(mask), K=K_LM).best
    b = other.estimate(rgb, bbox=mask_bbox(mask), K=K_LM).best
    assert a.template_index == b.template_index
    assert abs(a.score - b.score) < 1e-3
    with pytest.raises(BankMismatch):
        load_bank(tmp_path / "bank.npz", expected_model_hash="0" * 64)
    # Rebuilding the index (an object added, another removed) restacks the objects' prepared arrays, which
    # point into the current index: one copy of the descriptors, and the same answers.
    other.add_bank("copy", "copy", load_bank(tmp_path / "bank.npz"))
    other.remove("driller")
    assert other.object_ids == ["copy"]
    assert other._served["copy"].prepared.masked is other.index.masked[0]
    assert np.shares_memory(other._served["copy"].prepared.fine_codes, other.index.fine_codes)
    c = other.estimate(rgb, bbox=mask_bbox(mask), K=K_LM).best
    assert (c.object_id, c.template_index, c.score) == ("copy", b.template_index, b.score)
    other.remove("copy")
    assert other.object_ids == []
    with pytest.raises(ObjectNotFound):
        other.templates("driller")


def ray_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.rad2deg(np.arccos(np.clip(cosine, -1.0, 1.0))))


def test_alignment_recovers_the_pose_from_a_shifted_box(engine, worker, driller):
    """A detector-like box (shifted by 10 % of its size, 15 % too large): with the alignment pass the rotation
    and the direction of the translation come out as from the exact box; without it, the translation follows
    the box off the object. (The depth still reads the box's size: the warp's scale is not pinned down well
    enough at this grid to correct it.) The pose from the templates, which the alignment moves (``pose_from``
    box: correspondences solve the translation without the box)."""
    bank = engine.built_bank
    default = engine.config
    rng = np.random.default_rng(5)
    errors: dict[int, list] = {0: [], 1: []}
    try:
        # On a grey backdrop, as photographs have one: the driller's near-black body on the renders' black would
        # leave the shifted box's crop no edge to align on.
        for R_true, t, rgb, mask in template_queries(worker, driller, bank, rng, background=128):
            x, y, w, h = mask_bbox(mask)
            box = np.array([x + 0.1 * w - 0.075 * w, y - 0.1 * h - 0.075 * h, 1.15 * w, 1.15 * h])
            for passes in (0, 1):
                engine.config = default.model_copy(update={"align_passes": passes, "align_templates": 3,
                                                             "search_scales": [1.0], "search_shifts": [],
                                                             "pose_from": "box"})
                best = engine.estimate(rgb, bbox=box, K=K_LM).best
                errors[passes].append((float(geodesic_deg(best.R_m2c, R_true)), ray_angle_deg(best.translation_mm, t)))
    finally:
        engine.config = default
    aligned, plain = np.array(errors[1]), np.array(errors[0])
    assert np.sum(aligned[:, 0] < 15) >= 5, aligned
    assert np.median(aligned[:, 0]) < 0.5 * np.median(plain[:, 0]), (aligned, plain)
    assert np.median(aligned[:, 1]) < 0.7 * np.median(plain[:, 1]), (aligned, plain)


def test_box_search_recovers_the_pose_from_a_box_that_cuts_the_object(engine, worker, driller):
    """A box 25 % too small and off-centre cuts the object: trying the box 1.2 times larger as well, and keeping
    the crop whose best template scores highest, brings the rotation back where the given box alone fails.
    With the templates' pose (``pose_from`` box): the pose from correspondences already recovers these
    rotations from the given box alone, so it would not show what the search does."""
    bank = engine.built_bank
    default = engine.config
    rng = np.random.default_rng(11)
    errors: dict[str, list] = {"given box": [], "search": []}
    try:
        for R_true, _t, rgb, mask in template_queries(worker, driller, bank, rng):
            x, y, w, h = mask_bbox(mask)
            box = np.array([x + 0.2 * w, y + 0.05 * h, 0.75 * w, 0.75 * h])
            for name, scales in (("given box", [1.0]), ("search", [1.0, 1.2])):
                engine.config = default.model_copy(update={"search_scales": scales, "search_shifts": [],
                                                             "align_passes": 0, "pose_from": "box"})
                best = engine.estimate(rgb, bbox=box, K=K_LM).best
                errors[name].append(float(geodesic_deg(best.R_m2c, R_true)))
    finally:
        engine.config = default
    searched, given = np.array(errors["search"]), np.array(errors["given box"])
    assert np.sum(searched < 15) > np.sum(given < 15), (searched, given)
    assert np.median(searched) < 0.7 * np.median(given), (searched, given)


def test_box_search_keeps_the_best_scoring_crop_and_stops_when_confident(engine, monkeypatch):
    """The search tries the scaled boxes in order, stops as soon as an answer is confident enough, and keeps
    the answer whose best template scores highest; without a confidence it tries every box."""
    from service import pipeline

    default = engine.config
    scales_only = default.model_copy(update={"search_shifts": []})  # the scaled boxes only (shifts: the next test)
    tried: list[float] = []
    answers = {1.0: (0.30, 0.2), 1.2: (0.50, 0.9), 0.85: (0.40, 0.3)}  # box scale → (best score, confidence)

    def fake_answer(image, crop_source, box, K, index, top_k, object_ids, timer, align_passes):
        scale = round(float(crop_source[2] / box[2]), 2)
        tried.append(scale)
        score, confidence = answers[scale]
        candidate = pipeline.Candidate("o", "o", 0, score, np.eye(3), np.array([1.0, 0, 0, 0]), "crop", None,
                                       np.zeros(0), confidence, pair_inliers=int(100 * (1 - score)), pairs=100)
        return pipeline._Answer([candidate], np.zeros(2), score)

    monkeypatch.setattr(engine, "_answer", fake_answer)
    image = np.zeros((100, 100, 3), np.uint8)
    try:
        engine.config = scales_only.model_copy(update={"search_scales": [1.0, 1.2, 0.85], "search_below_confidence": 0.7})
        estimate = engine.estimate(image, bbox=[10, 10, 50, 50])
        assert estimate.best.score == 0.50 and estimate.boxes_tried == 2
        assert tried == [1.0, 1.2]  # 1.2's confidence 0.9 ends the search
        tried.clear()
        answers[1.2] = (0.50, 0.6)
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.50
        assert tried == [1.0, 1.2, 0.85]
        tried.clear()
        assert engine.estimate(image, bbox=[10, 10, 50, 50], box_search=False).best.score == 0.30
        assert tried == [1.0]  # the request turned the search off
        tried.clear()
        answers[1.0] = (0.30, None)
        engine.config = scales_only.model_copy(update={"search_scales": [1.0, 0.85], "search_below_confidence": 0.0})
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.40  # no confidence: search on
        assert tried == [1.0, 0.85]
        tried.clear()
        answers[1.0] = (0.30, 0.2)
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.30  # 0.2 is not below 0.0
        assert tried == [1.0]
        tried.clear()
        # search_keeps inliers: the crop whose answer has the most correspondence inliers (here the lowest score)
        engine.config = scales_only.model_copy(update={"search_scales": [1.0, 1.2, 0.85], "search_keeps": "inliers"})
        answers.update({1.0: (0.30, 0.2), 1.2: (0.50, 0.2), 0.85: (0.40, 0.2)})
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.30
        assert tried == [1.0, 1.2, 0.85]
        tried.clear()
        # search_keeps confidence: the crop whose best candidate is the most confident (here neither the best
        # score nor the most inliers); an answer without a confidence ranks below every one that has one
        engine.config = scales_only.model_copy(update={"search_scales": [1.0, 1.2, 0.85], "search_keeps": "confidence"})
        answers.update({1.0: (0.30, 0.2), 1.2: (0.50, 0.3), 0.85: (0.40, 0.6)})
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.40
        answers.update({0.85: (0.40, None)})
        assert engine.estimate(image, bbox=[10, 10, 50, 50]).best.score == 0.50
    finally:
        engine.config = default


def test_box_search_tries_the_shifted_boxes_after_the_scaled_ones(engine, monkeypatch):
    """With ``search_shifts`` the search goes on to the box moved left, right, up and down, in that order, until
    an answer is confident enough; the most confident one is kept under ``search_keeps=confidence``."""
    from service import pipeline
    from service.engine.geometry.crop import search_boxes

    default = engine.config
    sources: list[np.ndarray] = []
    passes: list[int] = []
    confidences = iter([0.2, 0.3, 0.1, 0.5, 0.9] * 2)

    def fake_answer(image, crop_source, box, K, index, top_k, object_ids, timer, align_passes):
        sources.append(np.asarray(crop_source))
        passes.append(align_passes)
        confidence = next(confidences)
        candidate = pipeline.Candidate("o", "o", 0, 0.5 - confidence / 10, np.eye(3), np.array([1.0, 0, 0, 0]), "crop",
                                       None, np.zeros(0), confidence)
        return pipeline._Answer([candidate], np.zeros(2), candidate.score)

    monkeypatch.setattr(engine, "_answer", fake_answer)
    try:
        engine.config = default.model_copy(update={"search_scales": [1.0, 1.2], "search_shifts": [0.1],
                                                     "search_below_confidence": 0.7, "search_keeps": "confidence"})
        estimate = engine.estimate(np.zeros((100, 100, 3), np.uint8), bbox=[20, 30, 40, 20])
        expected = search_boxes(np.array([20.0, 30, 40, 20]), [1.0, 1.2], [0.1])
        assert estimate.boxes_tried == 5 and len(sources) == 5  # the fifth (moved up, 0.9) is confident
        np.testing.assert_allclose(sources, expected[:5])
        assert estimate.best.confidence == 0.9
        assert passes == [default.align_passes] * 5  # search_align_passes None: every crop aligned alike
        passes.clear()
        engine.config = engine.config.model_copy(update={"align_passes": 1, "search_align_passes": 0})
        engine.estimate(np.zeros((100, 100, 3), np.uint8), bbox=[20, 30, 40, 20])
        assert passes == [1, 0, 0, 0, 0]  # the further crops without the alignment pass
    finally:
        engine.config = default


def test_bank_cell_points_are_the_surface_each_template_cell_shows(engine, driller):
    """Each masked cell's point lies on the driller's surface: a cell's depth is the mean over its object pixels,
    so within a fraction of a cell of it (``lift_cells`` is checked against its cell centres on its own)."""
    bank = engine.built_bank
    assert bank.points is not None and bank.points.shape == (*bank.masks.shape, 3)
    rng = np.random.default_rng(4)
    vertices = np.asarray(driller.trimesh.vertices)  # dense (12,655): a few mm apart, a cell is ~20 mm
    for template in rng.choice(len(bank), size=5, replace=False):
        points = bank.points[template][bank.masks[template]].astype(np.float64)
        known = np.isfinite(points).all(axis=1)
        assert known.mean() > 0.95
        distance = np.sqrt(((points[known][:, None, :] - vertices[None]) ** 2).sum(-1)).min(axis=1)
        cell_mm = bank.meta["distance_mm"] * bank.boxes[template, 2:].max() * 1.1 / 14 / bank.meta["focal_px"]
        assert np.median(distance) < 0.25 * cell_mm and np.percentile(distance, 90) < cell_mm, distance


def test_the_pnp_reads_lean_corrected_positions_and_the_centres_spread(engine, worker, driller, monkeypatch):
    """The engine's wiring of the two outline corrections: every pool template's lean comes from its own masked
    rows, and the PnP gets the sub-cell positions less that lean as its pixels and the matched cells' centres as
    the spread its depth correction matches."""
    from service.engine.pose import correspondence

    leans, pairings, solves = [], [], []

    def recording_lean(rows, locations, grid):
        leans.append(correspondence.template_lean(rows, locations, grid))
        return leans[-1]

    def recording_pairs(template_rows, query, grid, min_cosine, lean=None):
        pairings.append((len(template_rows), lean, leans[-1] if leans else None))
        return correspondence.cell_correspondences(template_rows, query, grid, min_cosine, lean)

    def recording_pnp(points, pixels, *args, spread_pixels=None, **kwargs):
        solves.append((np.asarray(pixels).copy(), None if spread_pixels is None else np.asarray(spread_pixels)))
        return correspondence.pnp_pose(points, pixels, *args, spread_pixels=spread_pixels, **kwargs)

    monkeypatch.setattr(pairs_module, "template_lean", recording_lean)
    monkeypatch.setattr(pairs_module, "pnp_pose", recording_pnp)
    monkeypatch.setattr(pairs_module, "cell_correspondences", recording_pairs)
    _, _, rgb, mask = next(template_queries(worker, driller, engine.built_bank, np.random.default_rng(10), count=1))
    engine.estimate(rgb, bbox=np.array(mask_bbox(mask), np.float64), K=K_LM)
    assert solves and pairings
    for rows, lean, computed in pairings:  # each template's pairs are made with its own lean, of its known cells
        assert lean is not None and lean.shape == (rows, 2)
        assert computed is not None and set(map(tuple, lean)) <= set(map(tuple, computed))
    for pixels, centres in solves:
        assert centres is not None and centres.shape == pixels.shape
        side = np.abs(pixels - centres)  # within half a cell of its centre (a cell is > 1 px here)
        assert side.max() > 0  # the positions carry sub-cell offsets, the centres do not
        cell_px = np.diff(np.unique(centres[:, 0])).min()
        assert side.max() <= 0.5 * cell_px + 1e-6


def test_the_pnp_runs_the_ransac_the_settings_name(engine, worker, driller, monkeypatch):
    from service.engine.pose import correspondence

    asked = []

    def recording_pnp(*args, **kwargs):
        asked.append(kwargs.get("ransac"))
        return correspondence.pnp_pose(*args, **kwargs)

    monkeypatch.setattr(pairs_module, "pnp_pose", recording_pnp)
    _, _, rgb, mask = next(template_queries(worker, driller, engine.built_bank, np.random.default_rng(11), count=1))
    default = engine.config
    try:
        for ransac in ("opencv", "guided"):
            asked.clear()
            engine.config = default.model_copy(update={"correspondence_ransac": ransac})
            engine.estimate(rgb, bbox=np.array(mask_bbox(mask), np.float64), K=K_LM, box_search=False)
            assert asked and set(asked) == {ransac}
    finally:
        engine.config = default


def _record_solves(engine, monkeypatch) -> list[dict]:
    """Wrap the correspondence stage's ``solve_pairs`` to record each call: its templates, whether it was a second
    solve (``known_pose``), its starting rotation, crop centre, result and the templates' poses."""
    calls: list[dict] = []
    solve = pairs_module.solve_pairs

    def recording(settings, grid, templates, template_indices, start, index, query, crop_box, camera, R_guess,
                  t_guess, pairs_made, known_pose=False):
        solved = solve(settings, grid, templates, template_indices, start, index, query, crop_box, camera, R_guess,
                       t_guess, pairs_made, known_pose=known_pose)
        calls.append({"templates": list(template_indices), "known_pose": known_pose, "R_guess": R_guess.copy(),
                      "centre": crop_box.centre.copy(), "solved": solved, "R_m2c": templates.R_m2c})
        return solved

    monkeypatch.setattr(pairs_module, "solve_pairs", recording)
    return calls


def _second_solves_on_nearest(calls: list[dict], frame_of) -> list[int]:
    """The indices of the recorded second solves, each checked to follow its query's first solve, to start from
    that solve's rotation and to take the templates nearest ``frame_of(first)`` (the solved pose in the
    templates' frame)."""
    again = [k for k, call in enumerate(calls) if call["known_pose"]]
    assert again, "no query was solved a second time"
    for k in again:
        first, second = calls[k - 1], calls[k]
        assert not first["known_pose"] and first["solved"] is not None
        assert np.array_equal(second["R_guess"], first["solved"].R_m2c)  # started from the first solve
        angles = [geodesic_deg(R, frame_of(first)) for R in first["R_m2c"]]
        nearest = np.sort(angles)[len(second["templates"]) - 1]
        assert all(angles[t] <= nearest + 1e-9 for t in second["templates"])
    return again

def test_the_rematch_solves_again_from_the_templates_nearest_the_first_pose(engine, worker, driller, monkeypatch):
    """``correspondence_rematch``: after the PnP on the best templates' pairs, the pairs of the
    ``correspondence_rematch_templates`` templates nearest its pose (in the crop's frame) are solved again from
    that pose without RANSAC, and the answer is the second solve wherever it keeps as many inliers; off (0), the
    engine solves once."""
    default = engine.config
    calls = _record_solves(engine, monkeypatch)
    queries = list(template_queries(worker, driller, engine.built_bank, np.random.default_rng(12), count=4))
    try:
        engine.config = default.model_copy(update={"correspondence_rematch": 0, "search_scales": [1.0],
                                                     "search_shifts": []})
        for _, _, rgb, mask in queries:
            engine.estimate(rgb, bbox=np.array(mask_bbox(mask), np.float64), K=K_LM)
        assert calls and not any(call["known_pose"] for call in calls)
        calls.clear()
        engine.config = default.model_copy(update={"correspondence_rematch": 1, "search_scales": [1.0],
                                                     "search_shifts": []})
        answers = []
        for _, _, rgb, mask in queries:
            answers.append(engine.estimate(rgb, bbox=np.array(mask_bbox(mask), np.float64), K=K_LM).best)
    finally:
        engine.config = default
    # with K the solved pose is in the camera's frame: the templates are nearest it seen from the crop
    for k in _second_solves_on_nearest(
            calls, lambda first: ray_alignment_rotation(K_LM, first["centre"]) @ first["solved"].R_m2c):
        first, second = calls[k - 1], calls[k]
        assert len(second["templates"]) == default.correspondence_rematch_templates
        assert set(second["templates"]) != set(first["templates"])
    rematched = [call["solved"] for call in calls if call["known_pose"] and call["solved"] is not None]
    answered = [best.R_m2c for best in answers if best.pose_source == "correspondences"]
    assert any(any(np.array_equal(R, solved.R_m2c) for R in answered) for solved in rematched)


def test_without_K_the_rematch_runs_where_the_solved_rotation_is_the_answer(engine, worker, driller, monkeypatch):
    """Crops without K: with ``correspondence_without_k`` the second solve runs in the crop's virtual camera from
    the first solve's pose, on the templates nearest it (the crop's frame is the templates' own), and its pose can
    be the answer; without that setting the templates' rotation is the answer, and nothing is solved again."""
    default = engine.config
    calls = _record_solves(engine, monkeypatch)
    crops = []
    for _, _, rgb, mask in template_queries(worker, driller, engine.built_bank, np.random.default_rng(12), count=4):
        x, y, w, h = mask_bbox(mask).astype(int)
        pad = int(0.1 * max(w, h))
        crops.append(np.ascontiguousarray(rgb[max(y - pad, 0):y + h + pad, max(x - pad, 0):x + w + pad]))
    try:
        engine.config = default.model_copy(update={"correspondence_without_k": False, "search_scales": [1.0],
                                                     "search_shifts": []})
        for crop in crops:
            assert engine.estimate(crop).best.pose_source == "templates"
        assert calls and not any(call["known_pose"] for call in calls)
        calls.clear()
        engine.config = default.model_copy(update={"correspondence_without_k": True, "search_scales": [1.0],
                                                     "search_shifts": []})
        answers = [engine.estimate(crop).best for crop in crops]
    finally:
        engine.config = default
    _second_solves_on_nearest(calls, lambda first: first["solved"].R_m2c)  # without K: already the crop's frame
    rematched = [call["solved"] for call in calls if call["known_pose"] and call["solved"] is not None]
    answered = [best.R_m2c for best in answers if best.pose_source == "correspondences"]
    assert any(any(np.array_equal(R, solved.R_m2c) for R in answered) for solved in rematched)


def test_translation_from_correspondences_does_not_read_the_box_size(engine, worker, driller):
    """A box 20 % too large and shifted (a loose detector box): the box-based depth follows the box's size,
    the depth solved from the template's cell correspondences does not; the rotation is the same either way
    (``pose_from`` "translation" keeps it), and "pnp" answers a rotation of its own."""
    bank = engine.built_bank
    default = engine.config
    rng = np.random.default_rng(8)
    depth_errors: dict[str, list] = {"box": [], "translation": [], "pnp": []}
    sources: dict[str, list] = {"box": [], "translation": [], "pnp": []}
    try:
        for _R_true, t, rgb, mask in template_queries(worker, driller, bank, rng):
            x, y, w, h = mask_bbox(mask)
            box = np.array([x - 0.05 * w, y - 0.15 * h, 1.2 * w, 1.2 * h])
            answers = {}
            for pose_from in depth_errors:
                engine.config = default.model_copy(update={"pose_from": pose_from, "search_scales": [1.0]})
                best = engine.estimate(rgb, bbox=box, K=K_LM).best
                depth_errors[pose_from].append(abs(best.translation_mm[2] - t[2]) / t[2])
                sources[pose_from].append(best.pose_source)
                answers[pose_from] = best
            assert np.array_equal(answers["translation"].R_m2c, answers["box"].R_m2c)
    finally:
        engine.config = default
    assert set(sources["box"]) == {"templates"}
    assert sources["translation"].count("correspondences") >= 5 and sources["pnp"].count("correspondences") >= 5
    box_error, solved = np.array(depth_errors["box"]), np.array(depth_errors["translation"])
    assert np.median(box_error) > 0.1, box_error  # the box's 20 % shows in its depth
    assert np.median(solved) < 0.5 * np.median(box_error), (solved, box_error)
    assert np.median(depth_errors["pnp"]) < 0.5 * np.median(box_error), (depth_errors["pnp"], box_error)


def test_banks_without_cell_points_use_the_calibration_without_pair_evidence(engine, worker, driller):
    """A format 2 bank (no cell points) has no pair evidence: its answers keep the templates' pose and are
    calibrated by the manifest's ``confidence_without_pairs``; a bank with points, by the main calibration."""
    import dataclasses

    from service.engine.match.bank import compact_bank
    from service.engine.pose.confidence import EVIDENCE, Calibrator

    def constant(probability: float, features: tuple[str, ...]) -> Calibrator:
        zeros = np.zeros(len(features))
        return Calibrator(features, zeros, np.ones(len(features)), zeros, float(np.log(probability / (1 - probability))))

    with_points = compact_bank(engine.built_bank)
    other = PoseEngine(engine.model, engine.config)
    other.add_bank("old", "old", dataclasses.replace(with_points, cell_points=None))
    other.calibrator, other.calibrator_without_pairs = constant(0.9, EVIDENCE), constant(0.3, EVIDENCE[:11])
    rgb, mask = render_query(worker, driller, engine.built_bank.R_m2c[42], np.array([20.0, -10.0, 900.0]))
    best = other.estimate(rgb, bbox=mask_bbox(mask), K=K_LM, box_search=False).best
    assert best.pairs == 0 and best.pose_source == "templates" and best.confidence == pytest.approx(0.3)
    other.add_bank("new", "new", with_points)
    other.remove("old")
    best = other.estimate(rgb, bbox=mask_bbox(mask), K=K_LM, box_search=False).best
    assert best.pairs > 0 and best.pose_source == "correspondences" and best.confidence == pytest.approx(0.9)


def test_a_query_the_first_stage_routed_gets_the_deeper_probe_behind_a_screen(engine, monkeypatch):
    """With many objects served the router hands the cascade a list of objects; the cascade's probe then reads
    ``routed_exact_probe`` fine candidates per object behind the ``routed_screen_*`` screen, and ``exact_probe``
    without a screen when every object's cascade runs."""
    import service.pipeline as pipeline

    depths: list[tuple] = []
    real = pipeline.score_templates

    def spy(*args):
        depths.append(args[-2:])  # probe, screen
        return real(*args)

    monkeypatch.setattr(pipeline, "score_templates", spy)
    image = np.full((96, 96, 3), 128, np.uint8)
    served_ids = [entry.object_id for entry in engine.index.objects]
    for routed in (None, served_ids):
        monkeypatch.setattr(engine.router, "route", lambda query, index, routed=routed: routed)
        engine.estimate(image, box_search=False)
    settings = engine.config
    assert settings.routed_exact_probe != settings.exact_probe and settings.routed_screen_probe > 0
    assert depths[0] == (settings.exact_probe, None)
    assert depths[-1] == (settings.routed_exact_probe, (settings.routed_screen_probe, settings.routed_screen_objects))
    depths.clear()
    engine.estimate(image, object_ids=served_ids, box_search=False)  # the client's own choice: not routed
    assert set(depths) == {(settings.exact_probe, None)}
    monkeypatch.setattr(engine.router, "route", lambda query, index: served_ids)
    monkeypatch.setattr(engine, "config", settings.model_copy(update={"routed_screen_probe": 0}))  # 0: no screen
    depths.clear()
    engine.estimate(image, box_search=False)
    assert set(depths) == {(settings.routed_exact_probe, None)}


def test_a_screen_keeping_fewer_objects_than_the_probe_is_a_settings_error():
    from pydantic import ValidationError

    from service.config import Settings

    with pytest.raises(ValidationError, match="routed_screen_objects"):
        Settings(routed_screen_objects=1, exact_objects=2)
    assert Settings(routed_screen_objects=1, exact_objects=2, routed_screen_probe=0).routed_screen_probe == 0


def test_read_ahead_of_mapped_rows_where_they_outgrow_half_the_memory_and_the_same_answers(engine, worker, driller,
                                                                                          tmp_path, monkeypatch):
    import service.pipeline as pipeline_module

    save_bank(tmp_path / "driller.npz", engine.built_bank)
    mapped = load_bank(tmp_path / "driller.npz", mmap=True)
    rows_bytes = mapped.prepared.masked.mapped_bytes
    assert rows_bytes == mapped.prepared.masked.codes.nbytes > 0
    assert load_bank(tmp_path / "driller.npz").prepared.masked.mapped_bytes == 0
    rng = np.random.default_rng(5)
    R_true, t, rgb, mask = next(template_queries(worker, driller, engine.built_bank, rng, count=1))
    box = mask_bbox(mask)
    answers = {}
    advised_points: list[list[int]] = []
    real_will_read_points = pipeline_module.ServedTemplates.will_read_points
    monkeypatch.setattr(pipeline_module.ServedTemplates, "will_read_points",
                        lambda self, templates: advised_points.append(templates) or
                        real_will_read_points(self, templates))
    for setting, memory, expected in (("auto", 2 * rows_bytes + 2, False), ("auto", 2 * rows_bytes - 2, True),
                                      ("on", 10**15, True), ("off", 1, False)):
        monkeypatch.setattr(pipeline_module, "physical_memory_bytes", lambda memory=memory: memory)
        served = PoseEngine(engine.model, Settings(shortlist=256, bank_read_ahead=setting))
        served.add_bank("driller", "driller", load_bank(tmp_path / "driller.npz", mmap=True))
        assert served.index.read_ahead == expected, (setting, memory)
        advised_points.clear()
        answers[setting, expected] = served.estimate(rgb, bbox=box, K=K_LM).best
        # the correspondence stage asks for its templates' cell points ahead only with the advice on
        assert bool(advised_points) == expected and all(templates for templates in advised_points)
    first = answers["off", False]
    for best in answers.values():
        assert best.template_index == first.template_index and np.allclose(best.R_m2c, first.R_m2c)



@pytest.fixture(scope="module")
def trained_engine(worker, driller):
    """The default (trained) model with the driller served: detection needs features that tell it from clutter."""
    eng = PoseEngine(FeatureModel.load(REPO / "models" / "default"), Settings(shortlist=256))
    bank, _ = eng.build_bank(driller, SPEC, worker)
    eng.add_bank("driller", "driller", bank)
    eng.built_bank = bank
    return eng


@pytest.mark.parametrize("view, t_mm, seed", [([0.3, -0.8, 0.5], [-180.0, -90.0, 900.0], 5),
                                               ([-0.5, -0.6, 0.4], [150.0, 80.0, 700.0], 6),
                                               ([0.1, -0.9, 0.3], [0.0, 0.0, 1200.0], 7)])
def test_detect_finds_the_object_in_a_whole_frame_of_clutter(trained_engine, worker, driller, view, t_mm, seed):
    """The driller rendered at a pose and place, on procedural clutter: the best detection's box is on it."""
    from service.engine.detect.boxes import box_iou
    from service.engine.detect.heads import procedural_backgrounds

    R = look_at_R_m2c(np.array([view]))[0]
    rgb, mask = render_query(worker, driller, R, np.array(t_mm))
    frame = np.where(mask[..., None], rgb, procedural_backgrounds(1, 640, seed=seed)[0][:480])
    truth = mask_bbox(mask)
    found = trained_engine.detect(frame, K=K_LM, max_detections=5)
    assert found.detections and found.proposals >= len(found.detections)
    best = found.detections[0]
    assert best.object_id == "driller" and box_iou(best.bbox[None], truth)[0] >= 0.5, (best.bbox, truth)
    assert best.candidate.translation_mm is not None and best.evidence.shape == (4,)
    keys = [d.rank_key for d in found.detections]
    assert keys == sorted(keys, reverse=True)
    if seed == 5:  # a frame four times as large is searched downscaled and answered in its own pixels
        large = np.repeat(np.repeat(frame, 2, axis=0), 2, axis=1)
        best_large = trained_engine.detect(large, K=np.diag([2.0, 2.0, 1.0]) @ K_LM, max_detections=1).detections[0]
        assert box_iou(best_large.bbox[None], truth * 2)[0] >= 0.5, (best_large.bbox, truth * 2)
    with pytest.raises(ObjectNotFound):
        trained_engine.detect(frame, object_ids=["nope"])


def test_detect_is_bounded_however_many_objects_are_served(trained_engine):
    """A detection fits at most a few heads itself (the rest wait for the background fit) and verifies the
    proposals of at most ``detect_objects_verified`` objects."""
    from service.engine.detect.detector import FITS_PER_DETECTION, Detector

    engine = PoseEngine(trained_engine.model, trained_engine.config.with_changes(detect_objects_verified=2))
    count = FITS_PER_DETECTION + 2
    engine.add_banks([(f"o{k}", f"copy {k}", trained_engine.built_bank) for k in range(count)])
    fresh = Detector(engine.detector.config, engine.detector.background, engine.detector.calibrator)
    assert len(fresh.heads(engine, engine.object_ids, fit_at_most=3)) == 3
    assert len(fresh.heads(engine, engine.object_ids)) == count  # without a bound, every one
    frame = np.full((480, 640, 3), 90, np.uint8)
    engine.detector = fresh
    found = engine.detect(frame, max_detections=100, min_confidence=0.0)
    assert found.objects_searched == count and found.objects_verified == 2
    assert found.proposals <= 2 * engine.config.detect_proposals_per_object
    assert len({d.object_id for d in found.detections}) <= 2
