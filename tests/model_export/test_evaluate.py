"""``posebank eval`` on real LM-O (read in place from ../shared/data/lmo_bop): BOP loading, the two protocols
end to end through the service engine with a small template set, the bank cache, and the report schema."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model_export import bop
from model_export.evaluate import (
    EvalConfig,
    _score_query,
    bank_cache_path,
    confidence_summary,
    engine_settings,
    expected_identity,
    jitter_box,
    markdown_table,
    select_evenly,
    template_spec,
)
from service.cli import main as cli_main
from service.config import Settings
from service.engine.render.templates import TemplateSpec
from service.errors import InvalidInput

REPO_ROOT = Path(__file__).resolve().parents[2]
LMO = REPO_ROOT / ".." / "shared" / "data" / "lmo_bop"
BASELINE_MODEL = REPO_ROOT / "models" / "effnet-lite0-none"

# Small real evaluations (2 objects: 5 can, 8 driller; 24 queries spread over scene 2; untrained
# single-layer features). MEASURED on this machine (2026-12, EGL, GT rotations projected onto SO(3)):
#   bbox,  full-0 views (42) x in-plane 45° (336 templates/object):   class acc 100.0, Acc15 25.0, Acc30 45.8
#          (the coarse grid alone caps Acc15: oracle_acc15 = 33.3, the nearest template is 14-29° from most GT poses)
#   paper, upper-1 views (71), no in-plane (71 templates/object):     class acc 100.0, Acc15 100.0 (oracle 100.0)
# The floors below sit well under these, so renderer/ORT noise passes but a broken crop, frame or
# pose convention (which sends errors to ~90-180° or class accuracy to chance, 50%) fails.
SMALL_OBJECTS = "5,8"
SMALL_QUERIES = 24
BBOX_FLOOR = {"class_accuracy": 80.0, "acc15": 12.0, "acc30": 25.0}
PAPER_FLOOR = {"class_accuracy": 80.0, "acc15": 70.0}

REQUIRED_KEYS = {"protocol", "n_queries", "acc15", "acc15_per_object", "class_accuracy", "median_error_deg", "model",
                 "spec", "timing", "banks", "pose_acc15_given_class", "accuracy_curve", "per_object"}


def test_bop_loader_reads_the_lmo_ground_truth():
    instances = bop.load_instances(LMO, [1, 5, 6, 8], min_visib=0.5)
    assert len(instances) == 643  # the baseline-notes setting
    counts = {o: sum(i.obj_id == o for i in instances) for o in (1, 5, 6, 8)}
    assert counts == {1: 162, 5: 179, 6: 124, 8: 178}
    assert len(bop.load_instances(LMO, [5])) == 199  # no visibility filter
    first = instances[0]
    # the files' rotations are up to ~1% non-orthonormal; the loader projects them onto SO(3)
    for inst in instances:
        np.testing.assert_allclose(inst.R_m2c @ inst.R_m2c.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(inst.R_m2c) == pytest.approx(1.0, abs=1e-9)
    assert first.K[0, 0] == pytest.approx(572.4114)
    assert first.t_m2c_mm[2] > 100  # mm, in front of the camera
    assert bop.read_rgb(first.rgb_path).shape == (480, 640, 3)
    # the GT origin projects inside the full-silhouette box (conventions: X_cam = R X + t, OpenCV K)
    for inst in instances[:50]:
        uv = inst.K @ inst.t_m2c_mm
        u, v = uv[:2] / uv[2]
        x, y, w, h = inst.bbox_obj
        assert x <= u <= x + w and y <= v <= y + h, inst.key
    info = bop.load_models_info(LMO)
    assert info[8]["diameter"] == pytest.approx(261.472)
    assert bop.mesh_path(LMO, 8).name == "obj_000008.ply"
    with pytest.raises(InvalidInput):
        bop.mesh_path(LMO, 2)


def test_protocol_specs_and_settings():
    settings = Settings()
    bbox = template_spec("bbox", settings)
    assert (bbox.views, bbox.inplane_step_deg, bbox.metric_crop_mm) == (settings.views, settings.inplane_step_deg, None)
    assert template_spec("bbox", settings, "full-1", 20.0).views == "full-1"
    paper = template_spec("paper", settings)
    assert (paper.views, paper.inplane_step_deg, paper.metric_crop_mm) == ("upper-2", 360.0, 200.0)
    assert engine_settings("paper").crop_margin == 1.0  # the GT-pose crop is the model input as is
    assert engine_settings("bbox").crop_margin == settings.crop_margin
    assert engine_settings("paper").search_scales == [1.0]  # its crop has the templates' metric size: no search
    assert engine_settings("paper").search_shifts == []
    assert engine_settings("bbox").search_scales == settings.search_scales
    # aligned by construction too: the templates' rotation, not one solved in the crop's virtual camera
    assert not engine_settings("paper").correspondence_without_k
    assert engine_settings("bbox").correspondence_without_k == settings.correspondence_without_k
    with pytest.raises(InvalidInput):
        template_spec("nope", settings)


def test_bank_cache_key_changes_with_model_mesh_and_spec(tmp_path):
    spec = TemplateSpec(views="full-1")
    base = bank_cache_path(tmp_path, "a" * 64, 5, "m" * 64, spec)
    assert base == bank_cache_path(tmp_path, "a" * 64, 5, "m" * 64, TemplateSpec(views="full-1"))
    others = [bank_cache_path(tmp_path, "b" * 64, 5, "m" * 64, spec),
              bank_cache_path(tmp_path, "a" * 64, 8, "m" * 64, spec),
              bank_cache_path(tmp_path, "a" * 64, 5, "n" * 64, spec),
              bank_cache_path(tmp_path, "a" * 64, 5, "m" * 64, TemplateSpec(views="full-1", inplane_step_deg=20))]
    assert len({base, *others}) == 5


def test_jitter_box_is_seeded_and_bounded():
    box = np.array([100.0, 50.0, 80.0, 40.0])
    np.testing.assert_array_equal(jitter_box(box, 0.0, np.random.default_rng(0)), box)
    a = np.stack([jitter_box(box, 0.1, np.random.default_rng(7)) for _ in range(2)])
    np.testing.assert_array_equal(a[0], a[1])
    rng = np.random.default_rng(1)
    boxes = np.stack([jitter_box(box, 0.1, rng) for _ in range(500)])
    centres = boxes[:, :2] + boxes[:, 2:] / 2
    assert np.all(np.abs(centres - [140.0, 70.0]) <= [8.0 + 1e-9, 4.0 + 1e-9])
    assert np.all((boxes[:, 2:] >= box[2:] * 0.9 - 1e-9) & (boxes[:, 2:] <= box[2:] * 1.1 + 1e-9))
    assert boxes[:, 2].std() > 1.0  # it does move


def test_select_evenly_spreads_and_keeps_order():
    items = list(range(100))
    assert select_evenly(items, None) == items
    picked = select_evenly(items, 5)
    assert picked == [0, 25, 50, 74, 99]
    assert select_evenly(items, 500) == items


def test_evaluate_module_does_not_import_torch():
    code = ("import sys, model_export.evaluate, model_export.metrics, model_export.bop; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT).returncode == 0


def _run_eval(tmp_path: Path, name: str, *extra: str) -> dict:
    out = tmp_path / f"{name}.json"
    argv = ["eval", "--dataset", str(LMO), "--objects", SMALL_OBJECTS, "--model", str(BASELINE_MODEL),
            "--min-visib", "0.5", "--limit", str(SMALL_QUERIES), "--cache-dir", str(tmp_path / "banks"),
            "--out", str(out), *extra]
    assert cli_main(argv) == 0
    return json.loads(out.read_text())


def _check_schema(report: dict, protocol: str) -> None:
    assert set(report) >= REQUIRED_KEYS
    assert report["protocol"] == protocol
    assert report["n_queries"] == SMALL_QUERIES == len(report["queries"])
    assert set(report["acc15_per_object"]) == {"5", "8"}
    assert report["model"]["hash"] and report["model"]["name"] == "effnet-lite0-none"
    for key in ("acc15", "class_accuracy"):
        assert 0.0 <= report[key] <= 100.0
    n_per_object = [report["per_object"][o]["n"] for o in ("5", "8")]
    assert sum(n_per_object) == SMALL_QUERIES and min(n_per_object) >= 8  # both objects are really queried
    # the overall Acc15 is the query-weighted mean of the per-object ones
    weighted = sum(report["acc15_per_object"][o] * report["per_object"][o]["n"] for o in ("5", "8")) / SMALL_QUERIES
    assert report["acc15"] == pytest.approx(weighted, abs=0.01)
    # and it is recomputable from the per-query records (error < 15 and right class)
    records = report["queries"]
    recount = 100.0 * np.mean([r["error_deg"] < 15 and r["pred_obj"] == r["obj_id"] for r in records])
    assert report["acc15"] == pytest.approx(recount, abs=0.01)
    curve = report["accuracy_curve"]
    assert curve["thresholds_deg"][0] == 5.0 and curve["thresholds_deg"][-1] == 45.0
    assert np.all(np.diff(curve["acc"]) >= 0)
    assert report["timing"]["per_query_ms_mean"] > 0
    assert "|" in markdown_table(report)
    # a right-class template within 15° means some template of that object is within 15°: the best template
    # is one of its bank poses (off-axis corrected the same way here), so its Acc15 can never beat the
    # oracle; the refined answer may (it moves off the grid), but never by more than the refinement radius, and
    # the pose from correspondences by no more than that plus its own limit on the turn from the refined pose
    assert report["template_acc15"] <= report["oracle_acc15"] + 1e-9
    settings = report["engine_settings"]
    for r in records:
        R = np.array(r["R_m2c"]).reshape(3, 3)  # the answer itself (4 decimals), for error analyses
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-3)
        if r["pred_obj"] == r["obj_id"]:
            assert r["oracle_error_deg"] <= r["template_error_deg"] + 1e-3, r
            radius = settings["refine_radius_deg"] + (settings["correspondence_max_turn_deg"]
                                                      if r["pose_source"] == "correspondences" else 0.0)
            assert abs(r["error_deg"] - r["template_error_deg"]) <= radius + 1e-3, r
        else:
            assert "template_error_deg" not in r


@pytest.mark.slow
def test_bbox_protocol_small_real_evaluation_meets_the_measured_floor_and_reruns_from_cache(tmp_path, capsys,
                                                                                           monkeypatch):
    report = _run_eval(tmp_path, "bbox", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45")
    _check_schema(report, "bbox")
    assert report["templates_per_object"] == {"5": 42 * 8, "8": 42 * 8}
    assert report["spec"]["metric_crop_mm"] is None
    assert all(not b["cached"] and b["build_s"] > 0 for b in report["banks"].values())
    assert (tmp_path / "bbox.png").is_file() and (tmp_path / "bbox.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "class-and-pose Acc15" in printed and "**all**" in printed
    acc30 = report["accuracy_curve"]["acc"][report["accuracy_curve"]["thresholds_deg"].index(30.0)]
    assert report["class_accuracy"] >= BBOX_FLOOR["class_accuracy"], report["class_accuracy"]
    assert report["acc15"] >= BBOX_FLOOR["acc15"], report["acc15"]
    assert acc30 >= BBOX_FLOOR["acc30"], acc30

    rerun = _run_eval(tmp_path, "bbox-again", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45")
    assert all(b["cached"] for b in rerun["banks"].values())
    assert [q["error_deg"] for q in rerun["queries"]] == [q["error_deg"] for q in report["queries"]]
    assert rerun["acc15"] == report["acc15"]

    # translation from the box-based estimate (K is given), and the detector protocol: the visible box with
    # seeded 10 % jitter, on the same cached banks and queries
    assert report["box"] == "obj" and report["translation"]["median_mm"] > 0
    assert 0 <= report["translation"]["add_recall_01d"] <= 100
    assert all("translation_error_mm" in q for q in report["queries"])
    detector = _run_eval(tmp_path, "detector", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45",
                         "--box", "visib", "--jitter", "0.1")
    assert all(b["cached"] for b in detector["banks"].values())
    assert detector["box"] == "visib" and detector["jitter"] == 0.1
    assert [q["key"] for q in detector["queries"]] == [q["key"] for q in report["queries"]]
    assert [q["error_deg"] for q in detector["queries"]] != [q["error_deg"] for q in report["queries"]]
    assert "box `visib`, jitter 0.1" in capsys.readouterr().out

    # without K (a client posting a box or a crop without intrinsics): no translation, the answer judged after
    # turning it from the crop's frame into the camera's; on these clean boxes about as often right as with K
    crops = _run_eval(tmp_path, "without-k", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45",
                      "--without-k")
    assert crops["without_k"] is True and report["without_k"] is False
    assert [q["key"] for q in crops["queries"]] == [q["key"] for q in report["queries"]]
    assert not any("translation_error_mm" in q for q in crops["queries"])
    assert abs(crops["acc15"] - report["acc15"]) <= 25, (crops["acc15"], report["acc15"])
    assert "without K" in capsys.readouterr().out

    # --class-from: each query's class comes from another report, and only that object's templates are searched.
    # Relabel every query as object 8: every answer must then be object 8, and queries of 8 that were already
    # classified 8 keep their best template (the cascade ranks each object's templates on their own; the
    # refined pose may move a little, as its pool no longer holds other objects' candidates).
    # Without the alignment pass: it re-crops around the best templates of whichever objects are searched, so
    # a restricted search may crop (and answer) differently, which is not what this checks.
    monkeypatch.setenv("POSEBANK_ALIGN_PASSES", "0")
    report = _run_eval(tmp_path, "bbox-unaligned", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45")
    assert report["engine_settings"]["align_passes"] == 0
    relabelled = {**report, "queries": [{**q, "pred_obj": 8} for q in report["queries"]]}
    (tmp_path / "all-8.json").write_text(json.dumps(relabelled))
    given = _run_eval(tmp_path, "given", "--protocol", "bbox", "--views", "full-0", "--inplane-step", "45",
                      "--class-from", str(tmp_path / "all-8.json"))
    assert given["class_from"] == str(tmp_path / "all-8.json")
    assert {q["pred_obj"] for q in given["queries"]} == {8}
    for before, after in zip(report["queries"], given["queries"]):
        if before["obj_id"] == before["pred_obj"] == 8:
            assert after["template"] == before["template"], (before, after)
    (tmp_path / "short.json").write_text(json.dumps({**report, "queries": report["queries"][:3]}))
    assert cli_main(["eval", "--dataset", str(LMO), "--objects", SMALL_OBJECTS, "--model", str(BASELINE_MODEL),
                     "--limit", str(SMALL_QUERIES), "--cache-dir", str(tmp_path / "banks"), "--views", "full-0",
                     "--inplane-step", "45", "--class-from", str(tmp_path / "short.json"),
                     "--out", str(tmp_path / "x.json")]) == 2

    # model_export/compare_models.py finds this report again (same model hash, spec and selection) and tables it
    capsys.readouterr()
    compare = _load_compare_models()
    table = tmp_path / "compare.md"
    assert compare.main([str(BASELINE_MODEL), "--dataset", str(LMO), "--objects", SMALL_OBJECTS, "--protocols", "bbox",
                         "--limit", str(SMALL_QUERIES), "--views", "full-0", "--inplane-step", "45",
                         "--reuse-from", str(tmp_path), "--out", str(table)]) == 0
    assert "reusing" in capsys.readouterr().out
    row = [line for line in table.read_text().splitlines() if "untrained single-layer baseline" in line]
    assert len(row) == 1 and f"**{report['acc15']:.1f}**" in row[0] and "| bbox |" in row[0]


def _load_compare_models():
    from model_export import compare_models

    return compare_models


@pytest.mark.slow
def test_paper_protocol_small_real_evaluation_meets_the_measured_floor(tmp_path):
    report = _run_eval(tmp_path, "paper", "--protocol", "paper", "--views", "upper-1")
    _check_schema(report, "paper")
    assert report["templates_per_object"] == {"5": 71, "8": 71}
    assert report["spec"]["metric_crop_mm"] == 200.0 and report["spec"]["inplane_step_deg"] == 360.0
    assert report["engine_settings"]["crop_margin"] == 1.0
    assert report["class_accuracy"] >= PAPER_FLOOR["class_accuracy"], report["class_accuracy"]
    assert report["acc15"] >= PAPER_FLOOR["acc15"], report["acc15"]


def test_add_and_add_s_of_a_pose_error():
    from model_export.evaluate import ObjectShape, translation_summary

    points = np.array([[50.0, 0, 0], [-50.0, 0, 0], [0, 20.0, 0], [0, -20.0, 0], [0, 0, 10.0], [0, 0, -10.0]])
    R = np.eye(3)
    t = np.array([0.0, 0.0, 500.0])
    flip = np.diag([-1.0, -1.0, 1.0])  # 180° about z maps this point set onto itself
    plain, symmetric = ObjectShape(points, 100.0, False), ObjectShape(points, 100.0, True)
    assert plain.add(R, t, R, t) == 0.0
    assert plain.add(R, t + [3.0, 4.0, 0.0], R, t) == pytest.approx(5.0)
    assert plain.add(flip, t, R, t) > 30  # ADD counts the flip as an error ...
    assert symmetric.add(flip, t, R, t) == pytest.approx(0.0, abs=1e-6)  # ... ADD-S does not
    records = [{"obj_id": 1, "pred_obj": 1, "translation_error_mm": 5.0, "add_mm": 5.0},
               {"obj_id": 1, "pred_obj": 1, "translation_error_mm": 30.0, "add_mm": 30.0},
               {"obj_id": 1, "pred_obj": 2, "translation_error_mm": 1.0}]  # wrong class: a miss, not in the median
    summary = translation_summary(records, [1], {1: plain})
    assert summary["median_mm"] == pytest.approx(17.5) and summary["median_pct_diameter"] == pytest.approx(17.5)
    assert summary["add_recall_01d"] == pytest.approx(100 / 3)  # 5 mm < 0.1 · 100 mm; 30 mm is not


class _Answer:
    def __init__(self, R_m2c):
        self.R_m2c, self.object_id, self.template_index, self.score = R_m2c, 1, 0, 0.5
        self.pose_source, self.confidence, self.evidence, self.translation_mm = "correspondences", None, np.zeros(3), None


class _TruthfulEngine:
    """Answers the instance's true rotation: in the camera's frame with K, in the crop's frame without (as the
    engine does), or, with ``frame_blind``, the camera-frame rotation whatever it is given."""

    def __init__(self, inst, frame_blind=False):
        self.inst, self.frame_blind = inst, frame_blind

    def estimate(self, image, bbox, K, object_ids=None):
        from service.engine.geometry.rotations import ray_alignment_rotation

        centre = np.array([bbox[0] + bbox[2] / 2, bbox[1] + bbox[3] / 2])
        R = self.inst.R_m2c
        if K is None and not self.frame_blind:
            R = ray_alignment_rotation(self.inst.K, centre) @ R
        return argparse.Namespace(best=_Answer(R), crop_centre=centre, boxes_tried=1, timing_ms={})


def test_answers_without_k_are_judged_turned_from_the_crops_frame_into_the_cameras():
    # the ape in an LM-O frame, its box well off the optical axis (so the crop's frame differs from the camera's)
    inst = max(bop.load_instances(LMO, [1], 0.5)[:40], key=lambda i: abs(i.bbox_obj[0] + i.bbox_obj[2] / 2 - i.K[0, 2]))
    off_axis = abs(inst.bbox_obj[0] + inst.bbox_obj[2] / 2 - inst.K[0, 2]) / inst.K[0, 0]
    assert np.degrees(np.arctan(off_axis)) > 8
    image = np.zeros((480, 640, 3), np.uint8)

    def error(engine, without_k):
        config = EvalConfig(dataset=LMO, model_dir=BASELINE_MODEL, protocol="bbox", without_k=without_k)
        return _score_query(engine, inst, image, config, {1: np.eye(3)[None]}, np.random.default_rng(0),
                            np.eye(3)[None])["error_deg"]

    assert error(_TruthfulEngine(inst), without_k=False) < 1e-3
    assert error(_TruthfulEngine(inst), without_k=True) < 1e-3
    # an answer left in the camera's frame though no K was given is judged off by the crop's turn
    assert error(_TruthfulEngine(inst, frame_blind=True), without_k=True) > 5


def test_box_option_reaches_the_config_and_the_identity():
    from model_export.evaluate import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--dataset", str(LMO), "--model", str(BASELINE_MODEL), "--out", "x.json",
                              "--box", "visib", "--jitter", "0.1"])
    config = config_from_args(args)
    assert (config.box, config.jitter, config.without_k) == ("visib", 0.1, False)
    assert expected_identity(config)["box"] == "visib"
    assert config_from_args(parser.parse_args(["--dataset", str(LMO), "--model", str(BASELINE_MODEL), "--out", "x",
                                               "--without-k"])).without_k
    with pytest.raises(SystemExit):
        parser.parse_args(["--dataset", "d", "--model", "m", "--out", "x", "--box", "amodal"])


def test_confidence_summary_measures_ranking_calibration_threshold_and_background():
    records = [{"pred_obj": 1, "obj_id": 1, "error_deg": 5.0, "score": 0.6, "confidence": 0.9},
               {"pred_obj": 1, "obj_id": 1, "error_deg": 40.0, "score": 0.7, "confidence": 0.2},
               {"pred_obj": 5, "obj_id": 1, "error_deg": 3.0, "score": 0.5, "confidence": 0.3},
               {"pred_obj": 1, "obj_id": 1, "error_deg": 14.9, "score": 0.4, "confidence": 0.8}]
    background = [{"confidence": 0.1}, {"confidence": 0.6}, {"confidence": 0.2}, {"confidence": 0.05}]
    summary = confidence_summary(records, background, threshold=0.5)
    assert summary["available"] and summary["right_share"] == 0.5
    assert summary["auroc"] == 1.0 and summary["auroc_of_score"] == 0.25  # the raw score ranks them badly
    assert summary["at_threshold"] == {"threshold": 0.5, "coverage": 50.0, "kept_accuracy": 100.0}
    assert summary["background"]["accepted_pct"] == 25.0 and summary["background"]["boxes"] == 4
    assert summary["risk_coverage"]["coverage"][-1] == 1.0
    assert confidence_summary([{**r, "confidence": None} for r in records], [], 0.5) == {"available": False}


def test_a_calibrated_model_reports_confidence_background_boxes_and_its_pictures(tmp_path):
    out = tmp_path / "calibrated.json"
    argv = ["eval", "--dataset", str(LMO), "--objects", SMALL_OBJECTS, "--model", str(REPO_ROOT / "models" / "default"),
            "--limit", "12", "--cache-dir", str(tmp_path / "banks"), "--views", "full-0", "--inplane-step", "90",
            "--background-per-frame", "1", "--out", str(out)]
    assert cli_main(argv) == 0
    report = json.loads(out.read_text())
    confidence = report["confidence"]
    assert confidence["available"] and 0 <= confidence["auroc"] <= 1 and 0 <= confidence["ece"] <= 1
    assert all(0 <= q["confidence"] <= 1 for q in report["queries"])
    background = confidence["background"]
    assert background["boxes"] >= 1 and 0 <= background["accepted_pct"] <= 100
    assert report["engine_settings"]["min_confidence"] == confidence["at_threshold"]["threshold"]
    assert (tmp_path / "calibrated-confidence.png").stat().st_size > 1000
