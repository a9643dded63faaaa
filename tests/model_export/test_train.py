"""Synthetic training data and the training loop: a tiny end-to-end run plus unit checks of the recipe."""

from __future__ import annotations

import argparse
import builtins
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export import data as data_module
from model_export.checkpoint import load_checkpoint, read_checkpoint
from model_export.data import (
    SHARED_ROOT,
    BackgroundSource,
    DataConfig,
    EvaluationDataError,
    add_occluders,
    assert_no_evaluation_data,
    image_sources,
    make_query,
    nearest_template,
    perturbed_appearance,
    random_light_rig,
    random_rotations,
    split_objects,
    training_object_sources,
)
from model_export.train import (
    add_arguments,
    data_config,
    epoch_batches,
    info_nce,
    main,
    masked_similarity,
    pose_soft_targets,
)
from service.engine.geometry.rotations import geodesic_deg
from service.engine.geometry.viewpoints import inplane_angles, template_rotations, view_directions, view_rotations

TINY_RUN_ARGS = [
    "--aggregator", "va", "--epochs", "3", "--batch-size", "4", "--lr", "3e-3", "--warmup-steps", "2",
    "--objects", "3", "--val-objects", "1", "--queries-per-object", "4", "--val-queries-per-object", "4",
    "--views", "full-0", "--inplane-step", "45", "--val-inplane-step", "90", "--render-size", "128",
    "--objects-per-batch", "2", "--baselines", "none", "--no-progress", "--query-lights", "random",
]


def _is_under_shared(path) -> bool:
    resolved = Path(path).resolve()
    return resolved == SHARED_ROOT or SHARED_ROOT in resolved.parents


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny `posebank train` run (3 objects, 4 queries each, 3 epochs), recording every file Python opens."""
    root = tmp_path_factory.mktemp("train")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(TINY_RUN_ARGS + ["--out", str(root / "run"), "--cache", str(root / "cache")])
    # The frozen backbone graph is a pure function of the backbone; reuse the shipped one (exporting it
    # again costs more than the rest of this run).
    shipped = Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-va"  # a backbone with every layer
    if (shipped / "manifest.json").is_file():
        shutil.copytree(shipped, root / "cache" / "backbones" / "effnet-lite0")
    opened: list[str] = []
    real_open = builtins.open

    def recording_open(file, *a, **k):
        if isinstance(file, (str, Path)):
            opened.append(str(file))
        return real_open(file, *a, **k)

    builtins.open = recording_open
    try:
        code = main(args)
    finally:
        builtins.open = real_open
    assert code == 0
    return {"run": root / "run", "cache": root / "cache", "opened": opened}


def test_tiny_training_run_lowers_the_loss(tiny_run):
    log = json.loads((tiny_run["run"] / "train_log.json").read_text())
    train_losses = [epoch["train_loss"] for epoch in log["epochs"]]
    assert len(train_losses) == 3
    assert train_losses[-1] < train_losses[0], f"training loss did not decrease: {train_losses}"
    assert all(np.isfinite(train_losses))


def test_training_log_schema(tiny_run):
    log = json.loads((tiny_run["run"] / "train_log.json").read_text())
    assert {"format_version", "settings", "data", "selection", "baselines", "steps", "epochs", "best",
            "total_time_s"} <= set(log)
    assert {"loss", "step", "epoch", "lr", "batch_acc"} <= set(log["steps"][0])
    assert [s["step"] for s in log["steps"]] == list(range(len(log["steps"])))
    assert log["steps"][0]["lr"] < log["steps"][-1]["lr"], "warm-up should start below the base rate"
    for epoch in log["epochs"]:
        assert {"epoch", "train_loss", "train_batch_acc", "val", "train_time_s", "elapsed_s"} <= set(epoch)
        assert np.isfinite(epoch["val"]["loss"])
    retrieval_keys = {"acc15", "object_acc", "pose_acc15", "pose_acc30", "median_error_deg", "oracle_acc15", "loss"}
    assert retrieval_keys <= set(log["best"]["val"])
    assert retrieval_keys <= set(log["baselines"]["none"])
    assert 0.0 <= log["best"]["val"]["acc15"] <= log["best"]["val"]["pose_acc15"] <= 1.0
    assert log["best"]["epoch"] in {1, 2, 3}
    assert log["settings"]["aggregator"] == "va" and log["settings"]["temperature"] == 0.1


def test_checkpoints_are_written_and_reload(tiny_run):
    run = tiny_run["run"]
    for epoch in (1, 2, 3):
        assert (run / f"epoch_{epoch:03d}.pt").is_file()
    aggregator, config = load_checkpoint(run / "best.pt")
    assert config["backbone"] == "effnet-lite0" and config["aggregator"] == "va"
    extra = read_checkpoint(run / "best.pt")["extra"]
    assert "acc15" in extra["val"] and extra["epoch"] in {1, 2, 3}
    json.dumps(extra)  # it goes into the model manifest
    last, _ = load_checkpoint(run / "epoch_003.pt")
    trained_weight = last.projections[0].weight
    from model_export.aggregators import build_aggregator

    initial = build_aggregator("va", aggregator.layer_channels, grid=aggregator.grid, seed=0)
    assert not torch.equal(trained_weight, initial.projections[0].weight), "training did not move the weights"


def test_layers_option_trains_an_aggregator_on_a_layer_subset(tiny_run):
    """--layers 0,1,2 trains from the same cache and its checkpoints rebuild the 3-layer VA."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tiny_run["run"].parent / "run-layers"
    args = parser.parse_args(TINY_RUN_ARGS + ["--epochs", "1", "--layers", "0,1,2", "--baselines", "",
                                              "--out", str(out), "--cache", str(tiny_run["cache"])])
    assert args.layers == (0, 1, 2) and main(args) == 0
    aggregator, config = load_checkpoint(out / "best.pt")
    assert aggregator.layers == [0, 1, 2] and config["aggregator_args"]["layers"] == [0, 1, 2]
    assert len(aggregator.projections) == 3
    assert json.loads((out / "train_log.json").read_text())["settings"]["layers"] == [0, 1, 2]
    tail = parser.parse_args(["--aggregator", "tail", "--layers", "1", "--out", str(out / "tail"),
                              "--cache", str(tiny_run["cache"])] + TINY_RUN_ARGS[2:])
    with pytest.raises(ValueError, match="--layers is for va/na/cwa"):
        main(tail)


def test_no_evaluation_data_is_ever_opened(tiny_run):
    opened = tiny_run["opened"]
    assert any("pybullet_data" in p for p in opened), "the check is vacuous: no training mesh was opened"
    assert not [p for p in opened if _is_under_shared(p)]


def test_training_sources_stay_outside_shared():
    sources = training_object_sources(80, seed=3)
    root = data_module.pybullet_data_dir()
    for source in sources:
        if source.path is not None:
            assert not _is_under_shared(root / source.path)
            assert (root / source.path).is_file()
    assert sum(s.procedural for s in sources) >= 10
    assert image_sources() and not [p for p in image_sources() if _is_under_shared(p)]
    with pytest.raises(EvaluationDataError):
        assert_no_evaluation_data(SHARED_ROOT / "data" / "lmo_bop" / "models" / "obj_000001.ply")


def test_split_is_by_object():
    sources = training_object_sources(20, seed=0)
    train, val = split_objects(sources, 4, seed=0)
    assert len(val) == 4 and len(train) == 16
    assert not {s.name for s in train} & {s.name for s in val}


def test_positive_is_the_nearest_template():
    R_views = view_rotations(view_directions(1, "full"))
    R_templates = template_rotations(R_views, inplane_angles(30.0))
    rng = np.random.default_rng(0)
    for R in random_rotations(20, rng):
        index, error = nearest_template(R, R_templates)
        # Independent formula: the angle of R_T^T R from its trace, over every template.
        traces = np.einsum("nji,jk,nki->n", R_templates, R, np.eye(3)[None].repeat(len(R_templates), 0))
        brute = np.degrees(np.arccos(np.clip((traces - 1) / 2, -1, 1)))
        assert index == int(np.argmin(brute))
        assert error == pytest.approx(brute.min(), abs=1e-6)
        assert error == pytest.approx(float(geodesic_deg(R_templates[index], R)), abs=1e-6)
        assert error < 25.0  # full-1 x 30 deg covers every rotation this closely
    index, error = nearest_template(R_templates[77], R_templates)
    assert index == 77 and error == pytest.approx(0.0, abs=1e-4)


def test_query_augmentation_gives_valid_crops():
    rng = np.random.default_rng(1)
    size = 160
    yy, xx = np.mgrid[0:size, 0:size]
    mask = (xx - 90) ** 2 + ((yy - 70) / 1.5) ** 2 < 30**2
    rgb = np.zeros((size, size, 3), np.uint8)
    rgb[mask] = (200, 120, 40)
    K = np.array([[300.0, 0, size / 2], [0, 300.0, size / 2], [0, 0, 1]])
    backgrounds = BackgroundSource()
    for _ in range(8):
        R = random_rotations(1, rng)[0]
        query = make_query(rgb, mask, K, R, rng, backgrounds, crop_size=224, margin=1.1)
        assert query.crop.dtype == np.uint8 and query.crop.shape == (224, 224, 3)
        assert query.crop.std() > 1.0  # background and object, not a blank image
        assert np.allclose(query.R_crop @ query.R_crop.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(query.R_crop) == pytest.approx(1.0)
        assert 0.0 <= query.occluded_fraction <= 0.3 + 1e-9
    for _ in range(10):
        image = backgrounds.sample(size, rng)
        assert image.dtype == np.uint8 and image.shape == (size, size, 3)
        assert add_occluders(image, mask, rng, backgrounds) <= 0.3 + 1e-9


def test_the_heavy_occlusion_level_covers_more_within_its_cap():
    from model_export.synthetic_eval import OCCLUSION_LEVELS

    size = 160
    yy, xx = np.mgrid[0:size, 0:size]
    mask = (xx - 80) ** 2 + ((yy - 80) / 1.5) ** 2 < 35**2
    backgrounds = BackgroundSource()
    covered = {}
    for name, level in OCCLUSION_LEVELS.items():
        rng = np.random.default_rng(5)
        covered[name] = np.array([add_occluders(np.zeros((size, size, 3), np.uint8), mask, rng, backgrounds,
                                                level.max_fraction, level.polygons) for _ in range(60)])
        assert covered[name].max() <= level.max_fraction + 1e-9
    assert covered["default"].max() <= 0.3 + 1e-9
    assert np.median(covered["heavy"]) > 1.5 * np.median(covered["default"])
    assert (covered["heavy"] > 0.3).any()


def test_random_light_rigs_and_the_dataset_key(monkeypatch):
    rng = np.random.default_rng(3)
    rigs = [random_light_rig(rng) for _ in range(200)]
    for rig in rigs:
        assert 0.0 < rig.ambient < 0.5 and 2 <= len(rig.lights) <= 3
        for direction, intensity, colour in rig.lights:
            assert np.linalg.norm(direction) == pytest.approx(1.0) and intensity >= 0.0
            assert max(colour) == pytest.approx(1.0) and min(colour) >= 0.8
        assert rig.lights[0][0][2] < 0  # the key light shines from the camera's side onto the object
    assert len({rig.lights[0][0] for rig in rigs}) == len(rigs)
    assert any(len(rig.lights) == 3 and rig.lights[2][0][2] > 0 for rig in rigs)  # some rim lights
    # The option is part of the cache key, and its default keeps the key datasets had before it existed (pinned
    # for renderer version 2; "bcfc56013d3ed6e0" before the renderer's version was part of it).
    assert DataConfig().key("h") != DataConfig(query_lights="random").key("h")
    assert DataConfig().key("e5aa0b995b23908915a094cd9e21b677e047d260423b153eb3d3af6583e8035d") == "065ef32387036b98"
    # Renders of another renderer are other data.
    current = DataConfig().key("h")
    monkeypatch.setattr(data_module, "RENDERER_VERSION", 1)
    assert DataConfig().key("h") != current


def test_grid_option_reaches_the_dataset_and_its_key():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    default = data_config(parser.parse_args(["--aggregator", "va", "--out", "x"]), 224)
    fine = data_config(parser.parse_args(["--aggregator", "va", "--out", "x", "--grid", "28"]), 224)
    assert default == DataConfig() and fine.grid == 28
    assert fine.key("h") != default.key("h")
    native = data_config(parser.parse_args(["--aggregator", "tail", "--out", "x", "--native-layers", "1"]), 224)
    assert native.native_layers == (1,) and native.key("h") not in {default.key("h"), fine.key("h")}
    with pytest.raises(SystemExit):  # a usage error, not a traceback
        parser.parse_args(["--aggregator", "tail", "--out", "x", "--native-layers", "1,x"])


def test_native_layers_keep_their_resolution_and_resize_to_the_same_numbers():
    from model_export.aggregators import _resize
    from model_export.data import BackboneFeatures

    shipped = Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-va"  # a backbone with every layer
    crops = np.random.default_rng(0).integers(0, 256, (2, 224, 224, 3), dtype=np.uint8)
    pooled = BackboneFeatures(shipped, 14, threads=1)(crops)
    features = BackboneFeatures(shipped, 14, threads=1, native_layers=(1,))
    native = features(crops)
    assert features.layer_shapes[1] == (40, 28, 28) and native[1].shape == (2, 40, 28, 28)
    assert pooled[1].shape == (2, 40, 14, 14)
    assert len(native) == len(pooled) == 4
    for layer in (0, 2, 3):
        assert np.array_equal(native[layer], pooled[layer])
    # an aggregator resizes the native map itself, to what the pooled cache held (up to float16 rounding)
    resized = _resize(torch.from_numpy(native[1].astype(np.float32)), (14, 14)).numpy()
    np.testing.assert_allclose(resized, pooled[1].astype(np.float32), atol=2e-2, rtol=1e-2)
    with pytest.raises(ValueError, match="native layers"):
        BackboneFeatures(shipped, 14, native_layers=(7,))


def test_perturbed_appearance_changes_colours_smoothly_and_keeps_the_shape():
    import trimesh

    from service.engine.render.mesh import Mesh

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=50.0)  # ~2 mm edges, like a scanned mesh
    sphere.visual.vertex_colors = np.tile([120, 90, 60, 255], (len(sphere.vertices), 1)).astype(np.uint8)
    mesh = Mesh(trimesh=sphere, diameter_mm=100.0, source_units="mm", name="ball")
    changed = perturbed_appearance(mesh, np.random.default_rng(0))
    assert np.array_equal(changed.trimesh.vertices, sphere.vertices) and np.array_equal(changed.trimesh.faces,
                                                                                        sphere.faces)
    before = sphere.visual.vertex_colors[:, :3].astype(float)
    after = changed.trimesh.visual.vertex_colors[:, :3].astype(float)
    assert np.abs(after - before).mean() > 3.0  # the colours really change...
    ratio = (after + 1) / (before + 1)
    assert ratio.max() < 2.5 and ratio.min() > 0.35  # ...by a bounded factor
    # ...and smoothly: neighbouring vertices change alike, unlike independent noise
    edges = sphere.edges_unique
    neighbour_step = np.abs(after[edges[:, 0]] - after[edges[:, 1]]).mean()
    shuffled = np.abs(after[edges[:, 0]] - after[np.random.default_rng(1).permutation(len(after))[edges[:, 1]]]).mean()
    assert neighbour_step < 0.5 * shuffled
    again = perturbed_appearance(mesh, np.random.default_rng(0))
    assert np.array_equal(again.trimesh.visual.vertex_colors, changed.trimesh.visual.vertex_colors)  # seeded
    assert DataConfig().key("h") != DataConfig(query_appearance="perturbed").key("h")


def test_masked_similarity_and_info_nce():
    torch.manual_seed(0)
    query = torch.randn(3, 8, 4, 4)
    template = query.clone()
    template[:, :, 0, :] = -template[:, :, 0, :]  # row 0 disagrees with the query, so masking it matters
    mask = torch.ones(3, 4, 4, dtype=torch.bool)
    mask[:, 0, :] = False
    similarity = masked_similarity(query, template, mask)
    assert torch.allclose(torch.diagonal(similarity), torch.ones(3), atol=1e-5)
    assert (similarity <= 1 + 1e-5).all()
    perfect = info_nce(torch.eye(4), temperature=0.1)
    uniform = info_nce(torch.zeros(4, 4), temperature=0.1)
    assert perfect < uniform and uniform == pytest.approx(np.log(4), rel=1e-5)


def test_pose_soft_targets_weight_near_poses_of_the_same_object():
    from service.engine.geometry.rotations import rot_z_deg

    base = random_rotations(1, np.random.default_rng(4))[0]
    # templates at 0°, 5°, 30° and 90° from query 0's pose; template 4 is as near as template 1 but another object
    angles = [0.0, 5.0, 30.0, 90.0, 5.0]
    template_R = np.stack([rot_z_deg(a) @ base for a in angles])
    query_R = template_R.copy()
    objects = np.array([0, 0, 0, 0, 1])
    targets = pose_soft_targets(query_R, template_R, objects, sigma_deg=10.0).numpy()
    assert np.allclose(targets.sum(axis=1), 1.0)
    row = targets[0]
    assert row[0] > row[1] > row[2] > row[3] >= 0 and row[4] == 0.0
    assert row[3] < 1e-6  # 9 sigma away
    assert targets[4, 4] == pytest.approx(1.0)  # alone of its object: one-hot
    # a tiny sigma is one-hot InfoNCE again
    sharp = pose_soft_targets(query_R, template_R, objects, sigma_deg=0.01)
    similarity = torch.randn(5, 5)
    assert torch.allclose(sharp, torch.eye(5), atol=1e-6)
    assert info_nce(similarity, 0.1, sharp) == pytest.approx(float(info_nce(similarity, 0.1)), rel=1e-5)


def test_epoch_batches_cover_every_pair_once():
    pair_objects = np.repeat(np.arange(9), 10)
    for objects_per_batch in (0, 3):
        batches = epoch_batches(pair_objects, 12, objects_per_batch, torch.Generator().manual_seed(0))
        assert sorted(np.concatenate(batches).tolist()) == list(range(len(pair_objects)))
        assert all(len(b) >= 2 for b in batches)
        if objects_per_batch:
            assert max(len(np.unique(pair_objects[b])) for b in batches) <= objects_per_batch


def test_backbone_cache_replaces_a_pruned_backbone(tmp_path, monkeypatch):
    """The feature cache needs every backbone layer; a single-layer (pruned) model folder there is re-exported."""
    import model_export.export as export_module
    from model_export.data import backbone_model_dir

    pruned = Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-none"
    target = tmp_path / "backbones" / "effnet-lite0"
    shutil.copytree(pruned, target)
    calls = []

    def fake_export(backbone_name, kind, out, **kwargs):
        calls.append((backbone_name, kind))
        shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-va", out)
        return out

    monkeypatch.setattr(export_module, "export_model", fake_export)
    out = backbone_model_dir("effnet-lite0", tmp_path)
    assert calls == [("effnet-lite0", "va")]
    assert json.loads((out / "manifest.json").read_text())["graph_io"][0]["outputs"] == ["feat0", "feat1", "feat2", "feat3"]
    assert backbone_model_dir("effnet-lite0", tmp_path) == out and len(calls) == 1  # kept once complete


def test_anchor_distance_and_anchored_pair_loss():
    import copy
    from types import SimpleNamespace

    from model_export.aggregators import build_aggregator
    from model_export.train import anchor_distance, pair_loss

    torch.manual_seed(1)
    x = torch.randn(2, 8, 3, 3)
    assert float(anchor_distance(x, x)) == pytest.approx(0.0, abs=1e-6)
    assert float(anchor_distance(x, 3.0 * x)) == pytest.approx(0.0, abs=1e-6)  # cosine: scale-free
    assert float(anchor_distance(x, -x)) == pytest.approx(2.0, abs=1e-6)

    rng = np.random.default_rng(2)
    channels, grid, batch = [6, 10], 4, 5
    split = SimpleNamespace(
        query_features=[rng.normal(size=(batch, c, grid, grid)).astype(np.float32) for c in channels],
        template_features=[rng.normal(size=(batch, c, grid, grid)).astype(np.float32) for c in channels],
        positive=np.arange(batch), template_mask=np.ones((batch, grid, grid), bool))
    aggregator = build_aggregator("va", channels, grid=grid, descriptor_dim=4, seed=0)
    reference = copy.deepcopy(aggregator).eval()
    index = np.arange(batch)
    plain, _ = pair_loss(aggregator, split, index, 0.1)
    at_start, _ = pair_loss(aggregator, split, index, 0.1, reference, anchor_weight=5.0)
    assert at_start.item() == pytest.approx(plain.item(), abs=1e-5)  # nothing has moved yet
    with torch.no_grad():
        for parameter in aggregator.parameters():
            parameter.add_(0.5 * torch.randn_like(parameter))
    moved_plain, _ = pair_loss(aggregator, split, index, 0.1)
    moved_anchored, _ = pair_loss(aggregator, split, index, 0.1, reference, anchor_weight=5.0)
    assert moved_anchored.item() > moved_plain.item() + 1e-3


def test_upright_query_cameras_stay_above_the_equator_and_keep_the_rest():
    from model_export.data import sample_query_cameras

    free = sample_query_cameras(400, 100.0, 480, np.random.default_rng(3))
    upright = sample_query_cameras(400, 100.0, 480, np.random.default_rng(3), upright=True)
    centre_z = lambda cam: np.einsum("nji,nj->ni", cam.R_m2c, -cam.t_m2c_mm)[:, 2]  # noqa: E731
    assert (centre_z(free) < 0).sum() > 100  # uniform rotations put about half the cameras below
    assert (centre_z(upright) > 0).all()
    np.testing.assert_allclose(upright.t_m2c_mm, free.t_m2c_mm)  # same distances and image positions
    kept = centre_z(free) > 0
    np.testing.assert_allclose(upright.R_m2c[kept], free.R_m2c[kept])
    for R in upright.R_m2c[:20]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0


def test_far_query_cameras_keep_their_distance_range_and_the_object_in_the_image():
    from model_export.data import sample_query_cameras

    far = sample_query_cameras(400, 100.0, 480, np.random.default_rng(5), distances=(8.0, 20.0))
    distance = np.linalg.norm(far.t_m2c_mm, axis=1)
    assert distance.min() >= 800.0 - 1e-6 and distance.max() <= 2000.0 + 1e-6
    assert distance.max() > 1800.0 and distance.min() < 1000.0  # the range is used, not one end of it
    centre = far.t_m2c_mm[:, :2] / far.t_m2c_mm[:, 2:] * far.K[0, 0] + far.K[:2, 2]
    radius = far.K[0, 0] * 50.0 / distance  # the object's half diameter in pixels
    assert (centre - radius[:, None] >= 0).all() and (centre + radius[:, None] <= 480).all()
