"""The bop19 protocol (model_export/bop19.py): results CSV, detections, GT validity and the runner end to end on a
tiny BOP-layout dataset written to tmp_path, with a fake engine whose answers' errors are known by hand."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from model_export import bop, bop19
from model_export.evaluate import EvalConfig, add_arguments, config_from_args
from service.errors import InvalidInput

FX = 500.0
K = [FX, 0.0, 320.0, 0.0, FX, 240.0, 0.0, 0.0, 1.0]
BOX_EXTENTS = (40.0, 60.0, 80.0)  # mm: the box mesh of both objects; diameter sqrt(40² + 60² + 80²) = 107.703 mm
DIAMETER = float(np.sqrt(40.0 ** 2 + 60.0 ** 2 + 80.0 ** 2))
I9 = np.eye(3).ravel().tolist()


def _instance(obj_id: int, t: list[float], visib: float, box: list[int]) -> tuple[dict, dict]:
    gt = {"cam_R_m2c": I9, "cam_t_m2c": t, "obj_id": obj_id}
    info = {"bbox_obj": box, "bbox_visib": box, "visib_fract": visib, "px_count_all": 100, "px_count_visib": 50}
    return gt, info


# image -> GT instances (object, t in mm, visib_fract, visible box). Image 1 has two instances of object 1 and an
# instance of object 2 that is 5 % visible (no target); image 3 is the one the fake engine answers without a
# translation.
SCENE = {
    0: [(1, [-100.0, 0.0, 1000.0], 0.8, [250, 220, 40, 40]), (2, [100.0, 0.0, 1000.0], 0.5, [350, 220, 40, 40])],
    1: [(1, [-100.0, 50.0, 1000.0], 0.6, [250, 250, 40, 40]), (1, [100.0, -50.0, 1000.0], 0.9, [350, 190, 40, 40]),
        (2, [0.0, 0.0, 1000.0], 0.05, [300, 220, 40, 40])],
    2: [(2, [0.0, 0.0, 1000.0], 0.7, [300, 220, 40, 40])],
    3: [(1, [0.0, 0.0, 1000.0], 0.7, [300, 220, 40, 40])],
}
TARGETS = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
           {"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1},
           {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
           {"scene_id": 1, "im_id": 2, "obj_id": 2, "inst_count": 1},
           {"scene_id": 1, "im_id": 3, "obj_id": 1, "inst_count": 1}]


def write_tiny_bop(root: Path) -> Path:
    """A BOP-layout dataset: models/ (two box meshes and models_info.json), test/000001/ (4 black 640x480 images,
    scene_gt, scene_gt_info, scene_camera) and test_targets_bop19.json."""
    import trimesh

    models = root / "models"
    models.mkdir(parents=True)
    for obj_id in (1, 2):
        trimesh.creation.box(extents=BOX_EXTENTS).export(models / f"obj_{obj_id:06d}.ply")
    (models / "models_info.json").write_text(json.dumps({str(o): {"diameter": DIAMETER} for o in (1, 2)}))
    scene = root / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    scene_gt, scene_info, scene_camera = {}, {}, {}
    for im_id, instances in SCENE.items():
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), np.zeros((480, 640, 3), np.uint8))
        pairs = [_instance(*inst) for inst in instances]
        scene_gt[str(im_id)] = [g for g, _ in pairs]
        scene_info[str(im_id)] = [i for _, i in pairs]
        scene_camera[str(im_id)] = {"cam_K": K, "depth_scale": 1.0}
    (scene / "scene_gt.json").write_text(json.dumps(scene_gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(scene_info))
    (scene / "scene_camera.json").write_text(json.dumps(scene_camera))
    (root / bop19.TARGETS_FILE).write_text(json.dumps(TARGETS))
    return root


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_tiny_bop(tmp_path / "tiny")


class _Candidate:
    def __init__(self, R, t, score, confidence, pose_source):
        self.R_m2c, self.translation_mm, self.score = R, t, score
        self.confidence, self.pose_source = confidence, pose_source


class FakeEngine:
    """Answers the pose of the GT instance of the asked object whose visible box centre is nearest the given box's:
    object 1 exactly (confidence 0.9, from correspondences), object 2 shifted 20 mm along x (no confidence, score
    0.4, from templates); in image 3 with no translation. Records every call."""

    def __init__(self, dataset: Path):
        self.instances = bop.load_instances(dataset, None, 0.0)
        self.calls: list[dict] = []

    def estimate(self, image, bbox, K, object_ids=None, top_k=1):
        self.calls.append({"box": np.asarray(bbox, np.float64), "object_ids": object_ids, "K": K, "top_k": top_k})
        centre = np.asarray(bbox[:2]) + np.asarray(bbox[2:]) / 2
        obj_id = int(object_ids[0])
        candidates = [i for i in self.instances if i.obj_id == obj_id and np.allclose(i.K, K)]
        inst = min(candidates, key=lambda i: np.linalg.norm(i.bbox_visib[:2] + i.bbox_visib[2:] / 2 - centre))
        if inst.frame_id == 3:
            best = _Candidate(inst.R_m2c, None, 0.7, 0.9, "templates")
        elif obj_id == 1:
            best = _Candidate(inst.R_m2c, inst.t_m2c_mm.copy(), 0.8, 0.9, "correspondences")
        else:
            best = _Candidate(inst.R_m2c, inst.t_m2c_mm + [20.0, 0.0, 0.0], 0.4, None, "templates")
        return argparse.Namespace(best=best, candidates=[best], timing_ms={}, crop_centre=centre, boxes_tried=1)


# ------------------------------------------------------------------------------------------ CSV
def test_results_csv_round_trip_and_format(tmp_path):
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rows = [bop19.ResultRow(2, 3, 5, 0.123456789, R, np.array([1.5, -2.25, 987.0625]), 0.5),
            bop19.ResultRow(2, 3, 8, 0.9, np.eye(3), np.array([0.0, 0.0, 500.0]), 0.5),
            bop19.ResultRow(2, 4, 5, 1e-7, np.eye(3), np.array([0.1, 0.2, 0.3]), 0.25)]
    path = bop19.write_results_csv(tmp_path / bop19.results_filename("posebank", "lmo"), rows)
    assert path.name == "posebank_lmo-test.csv"
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert len(fields) == 7 and fields[:3] == ["2", "3", "5"]
    assert [float(v) for v in fields[4].split(" ")] == R.ravel().tolist()  # row-major, space-separated
    assert [float(v) for v in fields[5].split(" ")] == [1.5, -2.25, 987.0625]
    back = bop19.read_results_csv(path)
    assert len(back) == 3
    for a, b in zip(rows, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    # BOP wants one time per image
    with pytest.raises(InvalidInput):
        bop19.write_results_csv(tmp_path / "x.csv", [rows[0], bop19.ResultRow(2, 3, 8, 0.5, R, rows[0].t, 0.7)])
    (tmp_path / "bad.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1\n")
    with pytest.raises(InvalidInput):
        bop19.read_results_csv(tmp_path / "bad.csv")
    (tmp_path / "times.csv").write_text("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1,0.5\n1,2,4,0.5,1 0 0 0 1 0 0 0 1,0 0 1,0.6\n")
    with pytest.raises(InvalidInput):
        bop19.read_results_csv(tmp_path / "times.csv")


def test_result_file_names():
    assert bop19.results_filename("posebank", "lmo") == "posebank_lmo-test.csv"
    assert bop19.dataset_name(Path("/data/lmo_bop")) == "lmo"
    assert bop19.dataset_name(Path("/data/ycbv")) == "ycbv"
    with pytest.raises(InvalidInput):
        bop19.results_filename("pose_bank", "lmo")
    with pytest.raises(InvalidInput):
        bop19.results_filename("", "lmo")


# ------------------------------------------------------------------------------------------ inputs
def test_detections_give_each_target_its_inst_count_best_scored_boxes_of_its_object(tmp_path):
    detections = [
        {"scene_id": 1, "image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.3, "time": 0.2},
        {"scene_id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10], "score": 0.9, "time": 0.2},
        {"scene_id": 1, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10], "score": 0.6, "time": 0.2},
        {"scene_id": 1, "image_id": 1, "category_id": 2, "bbox": [3, 3, 10, 10], "score": 0.99, "time": 0.2},  # other object
        {"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": [4, 4, 10, 10], "score": 0.5, "time": 0.1},  # other image
    ]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(detections))
    loaded = bop19.load_detections(path)
    targets = [{"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
               {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
               {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1}]
    boxes = bop19.detection_boxes(loaded, targets)
    # inst_count 2 in image 1: the 0.9 and the 0.6 detections of object 1 (not object 2's 0.99), best first
    assert [b["score"] for b in boxes[(1, 1, 1)]] == [0.9, 0.6]
    assert boxes[(1, 1, 1)][0]["box"].tolist() == [1, 1, 10, 10]
    assert [b["score"] for b in boxes[(1, 0, 1)]] == [0.5]
    assert boxes[(1, 2, 1)] == []  # no detection: no estimate, the target will count as missed
    assert bop19.detection_times(loaded) == {(1, 1): 0.2, (1, 0): 0.1}
    path.write_text(json.dumps({"not": "a list"}))
    with pytest.raises(InvalidInput):
        bop19.load_detections(path)


def test_valid_gt_are_the_inst_count_most_visible_instances(tiny):
    gt = bop19.load_ground_truth(tiny, TARGETS)
    # image 1: object 1's two instances (0.6, 0.9) are both targets (inst_count 2); object 2's is not a target object
    assert bop19.valid_ground_truth(gt[(1, 1)], [TARGETS[2]]) == {0: True, 1: True, 2: False}
    # with inst_count 1 only the 0.9-visible one (instance 1)
    assert bop19.valid_ground_truth(gt[(1, 1)], [{**TARGETS[2], "inst_count": 1}]) == {0: False, 1: True, 2: False}
    # the GT boxes: one per valid instance (both of object 1's in image 1 with inst_count 2, its best with 1)
    boxes = bop19.gt_boxes(gt, TARGETS, "visib")
    assert [b["box"].tolist() for b in boxes[(1, 1, 1)]] == [[250, 250, 40, 40], [350, 190, 40, 40]]
    assert [b["box"].tolist() for b in boxes[(1, 0, 2)]] == [[350, 220, 40, 40]]
    one = bop19.gt_boxes(gt, [{**TARGETS[2], "inst_count": 1}], "obj")
    assert [b["box"].tolist() for b in one[(1, 1, 1)]] == [[350, 190, 40, 40]]  # the 0.9-visible one
    # object 2 in image 1 is 5 % visible: no target in TARGETS; were the targets file to list it (BOP's visibility
    # and scene_gt_info's can disagree at the image border), it would be a target and get its box
    listed = bop19.gt_boxes(gt, [{"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1}], "visib")
    assert [b["box"].tolist() for b in listed[(1, 1, 2)]] == [[300, 220, 40, 40]]
    # the scoring keeps the files' rotations as written (no SO(3) projection)
    assert gt[(1, 0)][0].R_m2c.tolist() == np.eye(3).tolist()
    jittered = bop19.gt_boxes(gt, TARGETS, "visib", jitter=0.1, rng=np.random.default_rng(0))
    again = bop19.gt_boxes(gt, TARGETS, "visib", jitter=0.1, rng=np.random.default_rng(0))
    assert not np.allclose(jittered[(1, 0, 1)][0]["box"], [250, 220, 40, 40])
    np.testing.assert_array_equal(jittered[(1, 0, 1)][0]["box"], again[(1, 0, 1)][0]["box"])  # seeded


# ------------------------------------------------------------------------------------------ end to end
# What the fake engine's answers score, by hand (diameter d = 107.703 mm, f = 500 px, objects at Z = 1000 mm, the
# box's z in [-40, 40] mm):
# * object 1, exact: MSSD = MSPD = ADD = 0 (image 0: 1 target, image 1: 2 targets, both instances found); image 3's
#   answer has no translation, so no row: that target is missed. Object 1: 3 of 4 targets at every threshold:
#   AR_MSSD = AR_MSPD = ADD recall = 0.75.
# * object 2, shifted 20 mm along x: MSSD = 20 mm = 0.1857 d, correct at 0.20 ... 0.50 (7 of 10 thresholds):
#   AR_MSSD = 0.7. MSPD: a point at depth Z moves 500 * 20 / Z px, at most 10000 / 960 = 10.42 px (the near face,
#   Z = 960): correct at 15 ... 50 px (8 of 10): AR_MSPD = 0.8. ADD = 20 mm > 0.1 d = 10.77 mm: ADD recall 0.
# * pooled over the 6 targets (not the mean of the objects' ARs): MSSD at 0.05 ... 0.15: 3 of 6, at 0.20 ... 0.50:
#   5 of 6: AR_MSSD = (3 * 3/6 + 7 * 5/6) / 10 = 0.7333; MSPD at 5, 10: 3/6, at 15 ... 50: 5/6:
#   AR_MSPD = (2 * 3/6 + 8 * 5/6) / 10 = 0.7667; ADD(-S) recall = 3/6 = 0.5.
EXPECTED = {"ar_mssd": (3 * 3 / 6 + 7 * 5 / 6) / 10, "ar_mspd": (2 * 3 / 6 + 8 * 5 / 6) / 10, "add_s_recall_01d": 0.5}
EXPECTED_PER_OBJECT = {"1": {"ar_mssd": 0.75, "ar_mspd": 0.75, "add_s_recall_01d": 0.75, "n_targets": 4},
                       "2": {"ar_mssd": 0.7, "ar_mspd": 0.8, "add_s_recall_01d": 0.0, "n_targets": 2}}


def _check_scores(report: dict) -> None:
    assert report["n_targets"] == 6
    for key, value in EXPECTED.items():
        assert report[key] == pytest.approx(value, abs=1e-4), key
    assert report["ar_mean"] == pytest.approx((EXPECTED["ar_mssd"] + EXPECTED["ar_mspd"]) / 2, abs=1e-4)
    for obj_id, expected in EXPECTED_PER_OBJECT.items():
        for key, value in expected.items():
            assert report["per_object"][obj_id][key] == pytest.approx(value, abs=1e-4), (obj_id, key)
    np.testing.assert_allclose(report["per_object"]["2"]["recall_mssd"], [0, 0, 0] + [1] * 7)
    np.testing.assert_allclose(report["per_object"]["2"]["recall_mspd"], [0, 0] + [1] * 8)


def test_bop19_runner_end_to_end_on_a_tiny_dataset(tiny, tmp_path):
    engine = FakeEngine(tiny)
    config = EvalConfig(dataset=tiny, model_dir=tmp_path / "unused", protocol="bop19", box="visib")
    report, rows = bop19.evaluate_bop19(config, engine=engine)
    # one call per GT instance of each target (its inst_count most visible): 1 + 1 + 2 + 1 + 1; object and K given
    assert len(engine.calls) == 6
    assert all(c["top_k"] == 1 and c["K"] is not None for c in engine.calls)
    assert [c["object_ids"] for c in engine.calls] == [["1"], ["2"], ["1"], ["1"], ["2"], ["1"]]
    assert engine.calls[0]["box"].tolist() == [250, 220, 40, 40]  # bbox_visib, not jittered
    assert len(rows) == 5 and report["n_estimates"] == 5  # image 3's answer had no translation
    assert report["targets_without_estimate"] == 1
    _check_scores(report)
    # score = the confidence when there is one (object 1: 0.9), else the score (object 2: 0.4)
    assert sorted({(r.obj_id, r.score) for r in rows}) == [(1, 0.9), (2, 0.4)]
    # the answers' pose sources: object 1's three with a translation from correspondences; object 2's two and image
    # 3's from templates
    assert report["pose_source_share"] == pytest.approx({"correspondences": 3 / 6, "templates": 3 / 6})
    assert report["timing"]["images"] == 4 and report["timing"]["per_target_engine_ms"]["p50"] >= 0
    # the CSV next to the report, BOP-named, one time per image; scored again from the file, the same figures
    out = tmp_path / "runs" / "tiny.json"
    csv_path, plot_path = bop19.write_outputs(report, rows, out)
    assert csv_path == out.parent / "posebank_tiny-test.csv" and csv_path.is_file()
    assert plot_path is None or plot_path.is_file()
    written = json.loads(out.read_text())
    assert written["csv"] == str(csv_path) and written["ar_mssd"] == report["ar_mssd"]
    back = bop19.read_results_csv(csv_path)
    image1 = [r for r in back if r.im_id == 1]
    assert len(image1) == 2 and image1[0].time == image1[1].time > 0
    _check_scores(bop19.score_csv(csv_path, tiny))
    # --limit spreads over the targets: 2 of 5 = the first and the last (the image-3 miss)
    limited, _ = bop19.evaluate_bop19(EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", box="visib",
                                                 limit=2), engine=FakeEngine(tiny))
    assert limited["n_target_entries"] == 2 and limited["n_targets"] == 2
    assert limited["ar_mssd"] == pytest.approx(0.5)  # image 0's object 1 found, image 3's missed


def test_bop19_runner_with_a_detections_file(tiny, tmp_path):
    # detections for object 1 in image 0 (two: only the better-scored one is used, inst_count 1), and for both
    # instances of object 1 in image 1; none for object 2 or image 3: those three targets count as missed
    detections = [
        {"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": [250, 220, 40, 40], "score": 0.8, "time": 0.25},
        {"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": [350, 220, 40, 40], "score": 0.2, "time": 0.25},
        {"scene_id": 1, "image_id": 1, "category_id": 1, "bbox": [250, 250, 40, 40], "score": 0.7, "time": 0.5},
        {"scene_id": 1, "image_id": 1, "category_id": 1, "bbox": [350, 190, 40, 40], "score": 0.6, "time": 0.5},
    ]
    path = tmp_path / "cnos-fastsam_tiny_test.json"
    path.write_text(json.dumps(detections))
    engine = FakeEngine(tiny)
    config = EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", detections=path, method="posebankdet")
    report, rows = bop19.evaluate_bop19(config, engine=engine)
    assert [c["box"].tolist() for c in engine.calls] == [[250, 220, 40, 40], [250, 250, 40, 40], [350, 190, 40, 40]]
    assert report["csv_name"] == "posebankdet_tiny-test.csv" and report["detections"] == str(path)
    # 3 of 6 targets found exactly: recall 0.5 at every threshold
    assert report["n_targets"] == 6 and report["ar_mssd"] == pytest.approx(0.5) and report["ar_mspd"] == pytest.approx(0.5)
    assert report["per_object"]["2"]["ar_mssd"] == 0.0
    # the image's time includes the detector's
    assert all(r.time >= 0.25 for r in rows if r.im_id == 0) and all(r.time >= 0.5 for r in rows if r.im_id == 1)


def test_a_higher_scored_wrong_estimate_takes_the_place_of_a_right_one(tiny, tmp_path):
    # image 0, object 1 (inst_count 1): a wrong estimate (500 mm off) scored 0.95 and the exact one scored 0.5.
    # Only the best-scored is kept, so the target is missed (AR 0 for it), whatever the other estimate is
    R = np.eye(3)
    exact = np.array([-100.0, 0.0, 1000.0])
    rows = [bop19.ResultRow(1, 0, 1, 0.95, R, exact + [500.0, 0, 0], 0.1), bop19.ResultRow(1, 0, 1, 0.5, R, exact, 0.1)]
    target = [TARGETS[0]]
    assert bop19.score_results(rows, tiny, target)["ar_mssd"] == 0.0
    rows[1].score = 0.99
    assert bop19.score_results(rows, tiny, target)["ar_mssd"] == 1.0


def test_cli_options_reach_the_config(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--dataset", "d", "--model", "m", "--out", "x.json", "--protocol", "bop19",
                              "--box", "visib", "--jitter", "0.1", "--detections", "dets.json", "--method", "mine",
                              "--limit", "7"])
    config = config_from_args(args)
    assert (config.protocol, config.box, config.jitter, config.limit) == ("bop19", "visib", 0.1, 7)
    assert config.detections == Path("dets.json") and config.method == "mine"
    assert config_from_args(parser.parse_args(["--dataset", "d", "--model", "m", "--out", "x"])).method == "posebank"


def test_bop19_refuses_what_it_cannot_score(tiny, tmp_path):
    with pytest.raises(InvalidInput):  # no K: no translation to score
        bop19.evaluate_bop19(EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", without_k=True),
                             engine=FakeEngine(tiny))
    with pytest.raises(InvalidInput):  # BOP splits the file name at underscores
        bop19.evaluate_bop19(EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", method="my_method"),
                             engine=FakeEngine(tiny))
    (tiny / bop19.TARGETS_FILE).unlink()
    with pytest.raises(InvalidInput):
        bop19.evaluate_bop19(EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19"), engine=FakeEngine(tiny))


class DetectingEngine(FakeEngine):
    """``FakeEngine`` that also detects: each instance at least 10 % visible of the asked objects at its visible
    box (confidence 0.9), and one false alarm of object 2 in image 3, where object 2 is absent (0.3)."""

    def detect(self, image, K=None, object_ids=None, max_detections=10, min_confidence=0.0):
        frame = next(i.frame_id for i in self.instances if np.allclose(i.K, K) and
                     np.array_equal(bop.read_rgb(i.rgb_path), image))
        found = [argparse.Namespace(object_id=str(i.obj_id), bbox=i.bbox_visib, rank_key=0.9)
                 for i in self.instances if i.frame_id == frame and i.visib_fract >= 0.1
                 and str(i.obj_id) in object_ids]
        if frame == 3:
            found.append(argparse.Namespace(object_id="2", bbox=np.array([10.0, 10.0, 40.0, 40.0]), rank_key=0.3))
        return argparse.Namespace(detections=found)


def test_bop19_runner_with_its_own_detector(tiny, tmp_path):
    # every image has a different picture, so that the fake detector can tell them apart
    for im_id in SCENE:
        cv2.imwrite(str(tiny / "test" / "000001" / "rgb" / f"{im_id:06d}.png"), np.full((480, 640, 3), im_id, np.uint8))
    engine = DetectingEngine(tiny)
    config = EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", detect=True, method="posebankdet")
    report, rows = bop19.evaluate_bop19(config, engine=engine)
    detection = report["detection"]
    # every counted box found, the one false alarm ranked below them: AP 1 for both objects
    assert detection["ap"] == pytest.approx(1.0) and detection["recall50"] == pytest.approx(1.0)
    assert detection["per_object"]["1"]["positives"] == 4 and detection["per_object"]["2"]["positives"] == 2
    # absent pairs: object 1 in image 2; object 2 in image 1 (5 % visible: ignored) and image 3 (the false alarm)
    assert detection["absent_frames"] == 3 and detection["absent_frames_below_0_5"] == pytest.approx(1.0)
    assert len(detection["detections"]) == 7 and {"scene_id", "image_id", "category_id", "bbox", "score", "time"} \
        <= set(detection["detections"][0])
    # the 6D targets are answered from those boxes: object 1 exactly, object 2 20 mm off (as FakeEngine does)
    assert report["per_object"]["1"]["ar_mssd"] == pytest.approx(0.75)  # image 3's answer has no translation
    csv_path, _ = bop19.write_outputs(report, rows, tmp_path / "report.json")
    written = json.loads(Path(report["detection"]["file"]).read_text())
    assert len(written) == 7 and "detections" not in report["detection"]
    with pytest.raises(InvalidInput):
        bop19.evaluate_bop19(EvalConfig(dataset=tiny, model_dir=tmp_path, protocol="bop19", detect=True,
                                        detections=tmp_path / "x.json"), engine=engine)
