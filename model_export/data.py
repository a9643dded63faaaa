"""Synthetic training data for the aggregators: rendered queries paired with their nearest template.

Nothing here reads a real photograph or any evaluation object: the meshes are pybullet_data's shipped
models (random_urdfs, duck, teddy, bunny, mug, ...) plus procedural unions of trimesh primitives, and the
only images are procedural textures and the sample/texture images that matplotlib and pybullet_data ship
(used as backgrounds and occluder fills). :func:`assert_no_evaluation_data` guards every path we open.

Per object:

- Templates exactly as the engine makes them (``TemplateSpec`` + ``render_setup`` + ``inplane_crops``, the
  function ``iter_template_crops`` uses): origin on the optical axis, silhouette-box crops, in-plane copies
  by image rotation, black background.
- Queries: the object at a random rotation, distance and image position, rendered with the same renderer,
  under the templates' camera-fixed light rig or (``query_lights="random"``) a random rig per query — with
  the templates' rig, a query and its positive share their shading exactly, a cue no photograph has;
  with ``query_appearance="perturbed"``, rendered from the mesh with ``perturbed_appearance``'s colours
  (a smooth field over the surface, tint, exposure, desaturation) for the same reason;
  relit (gain, tint, gamma, a shading gradient), random occluders
  over up to ~30 % of the silhouette, composited through the mask onto a random background, colour
  jitter, blur, noise; then a detector-like box (amodal silhouette box, centre and size jittered by
  ±10 %) cut with the service's own ``square_crop``. The query pose in the crop frame is
  ``R_align(crop centre) @ R_m2c`` (baseline-notes lesson 1), as the service assumes.
- Positive = the template with the smallest geodesic distance to that crop-frame pose (in-plane
  included); its grid mask (``mask_to_grid``) is the mask M_j of method-spec §3.

The frozen backbone's features of every crop are cached on disk (float16) by :func:`build_dataset`, so an
epoch only runs the small aggregator. Each map larger than the aggregator grid is resized to the grid
before caching with the very call the aggregators make first (bilinear, align_corners=False); maps at or
below the grid, and the ``native_layers`` of the config, are cached at native size and the aggregator
resizes them itself, so training sees the same numbers as the exported graph, up to float16 rounding.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from model_export.data_queries import (  # noqa: F401  (named here too: the training side uses them)
    QUERY_APPEARANCES,
    QUERY_DISTANCES,
    QUERY_LIGHTS,
    BackgroundSource,
    QueryCamera,
    QueryCrop,
    add_occluders,
    jitter_box,
    make_query,
    nearest_template,
    photometric_jitter,
    random_light_rig,
    random_polygon,
    random_rotations,
    relight,
    sample_query_cameras,
)
from model_export.data_sources import (  # noqa: F401
    DATA_VERSION,
    MATPLOTLIB_IMAGES,
    MAX_OCCLUDED_FRACTION,
    NAMED_MESHES,
    PROCEDURAL_SHARE,
    PYBULLET_IMAGES,
    REPO_ROOT,
    SHARED_ROOT,
    EvaluationDataError,
    ObjectSource,
    assert_no_evaluation_data,
    colour_patches,
    image_sources,
    load_training_mesh,
    perturbed_appearance,
    procedural_mesh,
    pybullet_data_dir,
    split_objects,
    training_object_sources,
)
from service.engine.geometry.crop import mask_to_grid
from service.engine.geometry.viewpoints import inplane_angles, template_rotations
from service.engine.render.renderer import RENDERER_VERSION
from service.engine.render.templates import TemplateSpec, inplane_crops, iter_template_crops, render_setup

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------------------ features
class BackboneFeatures:
    """The frozen backbone as ONNX Runtime runs it in the service (its exported ``backbone.onnx``), with
    the maps larger than the aggregator grid resized to the grid exactly as the aggregators do first, except
    the ``native_layers``, which keep their own resolution."""

    def __init__(self, model_dir: Path, grid: int, threads: int = 2, native_layers: tuple[int, ...] = ()):
        import onnxruntime as ort

        self.manifest = json.loads((Path(model_dir) / "manifest.json").read_text())
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(Path(model_dir) / "backbone.onnx"), options,
                                            providers=["CPUExecutionProvider"])
        self.grid = (grid, grid)
        self.mean = np.asarray(self.manifest["normalization"]["mean"], np.float32)
        self.std = np.asarray(self.manifest["normalization"]["std"], np.float32)
        self.input_size = int(self.manifest["input_size"])
        size = self.input_size
        channels_strides = list(zip(self.manifest["backbone_layers"]["channels"],
                                    self.manifest["backbone_layers"]["strides"]))
        unknown = [layer for layer in native_layers if not 0 <= layer < len(channels_strides)]
        if unknown:
            raise ValueError(f"native layers {unknown}: the backbone has layers 0..{len(channels_strides) - 1}")
        self.layer_shapes = []
        for layer, (channels, stride) in enumerate(channels_strides):
            native = int(round(size / stride))
            side = native if layer in native_layers else min(native, grid)
            self.layer_shapes.append((int(channels), side, side))

    def __call__(self, crops: np.ndarray, batch_size: int = 32) -> list[np.ndarray]:
        """(N, S, S, 3) uint8 → per layer (N, C, h, w) float16: h = min(native, grid), or native for
        ``native_layers``."""
        import torch

        from model_export.aggregators import _resize

        outputs: list[list[np.ndarray]] = [[] for _ in self.layer_shapes]
        for start in range(0, len(crops), batch_size):
            x = (crops[start : start + batch_size].astype(np.float32) / 255.0 - self.mean) / self.std
            maps = self.session.run(None, {self.manifest["input_name"]: np.ascontiguousarray(x.transpose(0, 3, 1, 2))})
            for index, feature_map in enumerate(maps):
                if feature_map.shape[-1] > self.layer_shapes[index][-1]:
                    feature_map = _resize(torch.from_numpy(feature_map), self.grid).numpy()
                outputs[index].append(feature_map.astype(np.float16))
        return [np.concatenate(o) for o in outputs]


def backbone_model_dir(backbone_name: str, cache_dir: Path) -> Path:
    """Export (once) the frozen backbone to ``cache_dir/backbones/<name>`` and return that model folder."""
    from model_export.export import export_model

    out = Path(cache_dir) / "backbones" / backbone_name
    manifest = out / "manifest.json"
    if manifest.is_file():
        described = json.loads(manifest.read_text())
        if len(described["graph_io"][0]["outputs"]) != len(described["backbone_layers"]["channels"]):
            shutil.rmtree(out)  # a pruned backbone (e.g. copied from a single-layer model) lacks layers
    if not manifest.is_file():
        # VA reads every layer, so the exported backbone graph keeps them all (export prunes unread outputs).
        export_model(backbone_name, "va", out)
    return out


# ------------------------------------------------------------------------------------------------ dataset
@dataclass(frozen=True)
class DataConfig:
    """Everything that determines the cached dataset (its hash names the cache folder)."""

    objects: int = 64
    val_objects: int = 4
    queries_per_object: int = 40
    val_queries_per_object: int = 60
    views: str = "full-1"
    inplane_step_deg: float = 20.0       # positives: the service's default template set
    val_inplane_step_deg: float = 30.0   # validation bank (cheaper; its own nearest-template ceiling is reported)
    render_size: int = 320
    crop_size: int = 224
    crop_margin: float = 1.1
    grid: int = 14
    seed: int = 0
    version: int = DATA_VERSION
    query_lights: str = "fixed"  # "fixed": the templates' rig; "random": random_light_rig per query
    query_appearance: str = "same"  # "same": the template's colours; "perturbed": perturbed_appearance per object
    # layers cached at their own resolution even where it is finer than the grid (an aggregator that reads
    # them, like "tail", then sees the backbone's map itself; the others resize it to the grid as before)
    native_layers: tuple[int, ...] = ()

    def key(self, backbone_hash: str) -> str:
        fields = asdict(self)
        for name, default in (("query_lights", "fixed"), ("query_appearance", "same"), ("native_layers", ())):
            if fields[name] == default:  # keeps the keys of datasets cached before the option existed
                del fields[name]
        text = json.dumps({**fields, "backbone_hash": backbone_hash, "renderer": RENDERER_VERSION}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def template_spec(self, inplane_step_deg: float) -> TemplateSpec:
        return TemplateSpec(views=self.views, inplane_step_deg=inplane_step_deg, render_size=self.render_size,
                            crop_size=self.crop_size, crop_margin=self.crop_margin)


@dataclass
class SplitArrays:
    """One split in memory: features per layer, and the metadata of every query / template."""

    query_features: list[np.ndarray]       # per layer (N, C, h, w) float16
    template_features: list[np.ndarray]    # per layer (M, C, h, w) float16
    query_object: np.ndarray               # (N,) int
    query_R: np.ndarray                    # (N, 3, 3) crop-frame GT
    positive: np.ndarray                   # (N,) index into the templates
    positive_error_deg: np.ndarray         # (N,) geodesic distance query ↔ positive
    template_object: np.ndarray            # (M,) int
    template_R: np.ndarray                 # (M, 3, 3)
    template_mask: np.ndarray              # (M, H, W) bool grid masks
    occluded_fraction: np.ndarray          # (N,)
    objects: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.query_object)


@dataclass
class Dataset:
    train: SplitArrays
    val: SplitArrays
    meta: dict


def _object_arrays(source: ObjectSource, config: DataConfig, worker, backgrounds: BackgroundSource,
                   queries: int, full_bank: bool) -> dict:
    """Render and augment one object's queries and their positives (or its whole template bank)."""
    mesh = load_training_mesh(source)
    rng = np.random.default_rng(source.seed + 7)
    step = config.val_inplane_step_deg if full_bank else config.inplane_step_deg
    spec = config.template_spec(step)
    setup = render_setup(spec, mesh.diameter_mm)
    angles = inplane_angles(step)
    R_templates = template_rotations(setup.R_m2c, angles)
    size = config.render_size
    crops: list[np.ndarray] = []
    R_crop_list: list[np.ndarray] = []
    occluded: list[float] = []
    # its own generator, so the queries' poses are those of the "same" dataset
    query_mesh = (perturbed_appearance(mesh, np.random.default_rng(source.seed + 11))
                  if config.query_appearance == "perturbed" else mesh)
    while len(crops) < queries:
        cameras = sample_query_cameras(queries - len(crops), mesh.diameter_mm, size, rng)
        rigs = [random_light_rig(rng) for _ in cameras.R_m2c] if config.query_lights == "random" else None
        renders = worker.render_views(query_mesh, cameras.R_m2c, cameras.t_m2c_mm, cameras.K, size, size,
                                      lights=rigs)
        for render, R in zip(renders, cameras.R_m2c):
            if render.mask.sum() < 50:  # a sliver is no query; draw again
                continue
            query = make_query(render.rgb, render.mask, cameras.K, R, rng, backgrounds, config.crop_size,
                               config.crop_margin)
            crops.append(query.crop)
            R_crop_list.append(query.R_crop)
            occluded.append(query.occluded_fraction)
    R_crop = np.stack(R_crop_list)
    nearest = [nearest_template(R, R_templates) for R in R_crop]
    positive = np.array([n[0] for n in nearest])
    error = np.array([n[1] for n in nearest])
    template_crops, template_masks = [], []
    if full_bank:
        renders = worker.render_views(mesh, setup.R_m2c, np.array([0.0, 0.0, setup.distance_mm]), setup.K, size, size)
        for _, view_crops in iter_template_crops(renders, setup, spec):
            template_crops.append(view_crops.crops)
            template_masks.append(view_crops.masks)
        template_R = R_templates
    else:
        # Only the positives are needed: render their views once each, then the engine's in-plane crop.
        views = positive // len(angles)
        unique_views, view_slot = np.unique(views, return_inverse=True)
        renders = worker.render_views(mesh, setup.R_m2c[unique_views], np.array([0.0, 0.0, setup.distance_mm]),
                                      setup.K, size, size)
        for index, template in enumerate(positive):
            render = renders[view_slot[index]]
            view_crops = inplane_crops(render.rgb, render.mask, setup.principal_point,
                                       np.array([angles[template % len(angles)]]), spec.crop_size, spec.crop_margin)
            template_crops.append(view_crops.crops)
            template_masks.append(view_crops.masks)
        template_R = R_templates[positive]
        positive = np.arange(queries)
    grid_masks = mask_to_grid(np.concatenate(template_masks), (config.grid, config.grid))
    return {"query_crops": np.stack(crops), "query_R": R_crop, "positive": positive, "error": error,
            "occluded": np.array(occluded), "template_crops": np.concatenate(template_crops), "template_R": template_R,
            "template_mask": grid_masks, "faces": len(mesh.trimesh.faces), "diameter_mm": mesh.diameter_mm}


def calibration_crops(count: int, crop_size: int = 224, seed: int = 0, objects: int = 8,
                      render_backend: str = "egl") -> np.ndarray:
    """``count`` (N, S, S, 3) uint8 synthetic crops for int8 calibration (``model_export/quantize.py``).

    Queries of ``objects`` training objects (``posebank train``'s recipe: random backgrounds, occluders, box
    jitter) alternating with their positive templates (black background), so the activation ranges cover
    both kinds of crop the service embeds. Never evaluation data.
    """
    from service.engine.render.renderer import RenderWorker

    if count < 1:
        raise ValueError(f"need at least one calibration crop, got {count}")
    config = DataConfig(crop_size=crop_size, seed=seed)
    sources = training_object_sources(objects, seed)
    per_object = -(-count // (2 * len(sources)))
    backgrounds = BackgroundSource()
    worker = RenderWorker(backend=render_backend)
    crops = []
    try:
        for source in sources:
            arrays = _object_arrays(source, config, worker, backgrounds, per_object, full_bank=False)
            crops += [crop for pair in zip(arrays["query_crops"], arrays["template_crops"]) for crop in pair]
    finally:
        worker.close()
    return np.stack(crops[:count])


def _build_split(sources: list[ObjectSource], config: DataConfig, queries: int, full_bank: bool, worker,
                 features: BackboneFeatures, backgrounds: BackgroundSource, out_dir: Path, prefix: str,
                 progress: bool) -> dict:
    """Render, embed and write one split to ``out_dir/<prefix>_*``; returns its summary."""
    from tqdm import tqdm

    lists: dict[str, list[np.ndarray]] = {k: [] for k in ("query_object", "query_R", "positive", "error", "occluded", "template_object",
                             "template_R", "template_mask")}
    query_feats: list[list[np.ndarray]] = [[] for _ in features.layer_shapes]
    template_feats: list[list[np.ndarray]] = [[] for _ in features.layer_shapes]
    template_offset = 0
    object_info = []
    # Render + augment the next object on a helper thread while ONNX Runtime embeds the current one.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(_object_arrays, sources[0], config, worker, backgrounds, queries, full_bank)
        bar = tqdm(range(len(sources)), desc=f"{prefix} objects", disable=not progress, unit="obj")
        for index in bar:
            arrays = pending.result()
            if index + 1 < len(sources):
                pending = pool.submit(_object_arrays, sources[index + 1], config, worker, backgrounds, queries,
                                      full_bank)
            for layer, fm in enumerate(features(arrays["query_crops"])):
                query_feats[layer].append(fm)
            for layer, fm in enumerate(features(arrays["template_crops"])):
                template_feats[layer].append(fm)
            n_templates = len(arrays["template_crops"])
            lists["query_object"].append(np.full(queries, index))
            lists["query_R"].append(arrays["query_R"])
            lists["positive"].append(arrays["positive"] + template_offset)
            lists["error"].append(arrays["error"])
            lists["occluded"].append(arrays["occluded"])
            lists["template_object"].append(np.full(n_templates, index))
            lists["template_R"].append(arrays["template_R"])
            lists["template_mask"].append(arrays["template_mask"])
            template_offset += n_templates
            object_info.append({"name": sources[index].name, "path": sources[index].path,
                                "faces": arrays["faces"], "diameter_mm": round(arrays["diameter_mm"], 3)})
            if index == 0:
                _save_examples(out_dir / f"{prefix}_examples.png", arrays["query_crops"][:8],
                               arrays["template_crops"][:8])
    for layer in range(len(features.layer_shapes)):
        np.save(out_dir / f"{prefix}_query_l{layer}.npy", np.concatenate(query_feats[layer]))
        np.save(out_dir / f"{prefix}_template_l{layer}.npy", np.concatenate(template_feats[layer]))
    np.savez(out_dir / f"{prefix}_meta.npz", **{k: np.concatenate(v) for k, v in lists.items()})  # type: ignore[arg-type]
    errors = np.concatenate(lists["error"])
    return {"objects": object_info, "queries": int(len(errors)), "templates": int(template_offset),
            "positive_error_deg": {"mean": float(errors.mean()), "max": float(errors.max())},
            "occluded_fraction_mean": float(np.concatenate(lists["occluded"]).mean())}


def _save_examples(path: Path, queries: np.ndarray, templates: np.ndarray) -> None:
    """A contact sheet (top: queries, bottom: their positives) for eyeballing the recipe."""
    count = min(len(queries), len(templates))
    if count:
        sheet = np.concatenate([np.concatenate(list(queries[:count]), axis=1),
                                np.concatenate(list(templates[:count]), axis=1)], axis=0)
        cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


def build_dataset(config: DataConfig, cache_dir: str | Path = "cache", backbone_name: str = "effnet-lite0",
                  progress: bool = True, render_backend: str = "egl") -> Path:
    """Build (or find) the cached dataset for ``config``; returns its folder ``cache_dir/data-<key>``."""
    from service.engine.render.renderer import RenderWorker

    cache_dir = Path(cache_dir)
    model_dir = backbone_model_dir(backbone_name, cache_dir)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    out_dir = cache_dir / f"data-{config.key(manifest['backbone_hash'])}"
    if (out_dir / "meta.json").is_file():
        return out_dir
    if out_dir.exists():
        shutil.rmtree(out_dir)  # an interrupted build
    out_dir.mkdir(parents=True)
    started = time.perf_counter()
    sources = training_object_sources(config.objects, config.seed)
    train_sources, val_sources = split_objects(sources, config.val_objects, config.seed)
    features = BackboneFeatures(model_dir, config.grid, native_layers=tuple(config.native_layers))
    backgrounds = BackgroundSource()
    worker = RenderWorker(backend=render_backend)
    try:
        train = _build_split(train_sources, config, config.queries_per_object, False, worker, features,
                             backgrounds, out_dir, "train", progress)
        val = _build_split(val_sources, config, config.val_queries_per_object, True, worker, features,
                           backgrounds, out_dir, "val", progress) if val_sources else None
    finally:
        worker.close()
    meta = {"config": asdict(config), "backbone": backbone_name, "backbone_hash": manifest["backbone_hash"],
            "layer_shapes": [list(s) for s in features.layer_shapes],
            "layer_strides": manifest["backbone_layers"]["strides"], "train": train, "val": val,
            "build_time_s": round(time.perf_counter() - started, 1)}
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")  # written last: marks it complete
    return out_dir


def load_split(data_dir: Path, prefix: str, layers: int, mmap: bool = False) -> SplitArrays:
    mode: Literal["r"] | None = "r" if mmap else None
    meta = np.load(data_dir / f"{prefix}_meta.npz")
    info = json.loads((data_dir / "meta.json").read_text())[prefix]
    return SplitArrays(
        query_features=[np.load(data_dir / f"{prefix}_query_l{i}.npy", mmap_mode=mode) for i in range(layers)],
        template_features=[np.load(data_dir / f"{prefix}_template_l{i}.npy", mmap_mode=mode) for i in range(layers)],
        query_object=meta["query_object"], query_R=meta["query_R"], positive=meta["positive"],
        positive_error_deg=meta["error"], template_object=meta["template_object"], template_R=meta["template_R"],
        template_mask=meta["template_mask"], occluded_fraction=meta["occluded"],
        objects=[o["name"] for o in info["objects"]])


def load_dataset(data_dir: str | Path) -> Dataset:
    data_dir = Path(data_dir)
    meta = json.loads((data_dir / "meta.json").read_text())
    if "layer_strides" not in meta:  # caches written before the strides were recorded
        backbone_manifest = data_dir.parent / "backbones" / meta["backbone"] / "manifest.json"
        meta["layer_strides"] = json.loads(backbone_manifest.read_text())["backbone_layers"]["strides"]
    layers = len(meta["layer_shapes"])
    return Dataset(train=load_split(data_dir, "train", layers), val=load_split(data_dir, "val", layers), meta=meta)
