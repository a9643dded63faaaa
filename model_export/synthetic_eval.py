"""Engine-level validation on synthetic renders of held-out training objects (never LM-O).

``posebank eval`` measures on real LM-O images; settings must not be chosen there. This module gives the
same protocols on images nobody evaluates on: the validation objects of ``model_export.data``'s split (never
trained on), each registered through ``PoseEngine.build_bank`` like a user's mesh, and full query images
rendered at a random pose, distance and position under a random light rig with perturbed colours, composited
on a random background, partly covered by random occluders and jittered photometrically (the training
augmentations of ``model_export.data``). Each query then goes through ``PoseEngine.estimate`` with K and a
box: the amodal silhouette box (``obj``) or the visible one (``visib``, the silhouette minus occluders),
optionally jittered like a detector (``evaluate.jitter_box``, seeded). The error is the geodesic angle of
the full camera-frame rotation (no symmetry handling: the same for every variant compared).

``--paper`` runs ``posebank eval``'s paper protocol instead: each query (seen from above the object's equator)
is the ground-truth-pose crop (``crop.gt_pose_crop``), a square of ``PAPER_BOX_DIAMETERS`` object diameters,
matched without box and K against the paper's template set (``evaluate.template_spec("paper")``, its metric crop
scaled to the object alike) with the paper protocol's engine settings (``evaluate.engine_settings("paper")``, then
``--set``); the error is the viewpoint angle, as there.

Banks and queries are cached under ``cache/synthetic`` so that variants of the engine's settings are compared
on identical inputs. Usage (prints one table row per protocol)::

    python -m model_export.synthetic_eval --queries 60 [--set align_passes=0]
    python -m model_export.synthetic_eval --queries 60 --paper [--set correspondence_without_k=true]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from model_export.data import (
    MAX_OCCLUDED_FRACTION,
    QUERY_DISTANCES,
    BackgroundSource,
    DataConfig,
    add_occluders,
    load_training_mesh,
    perturbed_appearance,
    photometric_jitter,
    random_light_rig,
    relight,
    sample_query_cameras,
    split_objects,
    training_object_sources,
)
from model_export.evaluate import LazyRenderWorker, engine_settings, jitter_box, template_spec
from model_export.metrics import pose_view_direction, template_view_direction, viewpoint_error_deg
from service.config import Settings
from service.engine.geometry.crop import gt_pose_crop, mask_bbox
from service.engine.geometry.rotations import geodesic_deg, ray_alignment_rotation
from service.engine.match.bank import BANK_FORMAT_VERSION, load_bank, save_bank
from service.engine.render.renderer import RENDERER_VERSION
from service.engine.render.templates import TemplateSpec

logger = logging.getLogger(__name__)

DEFAULT_CACHE = Path("cache/synthetic")
IMAGE_SIZE = 480
PROTOCOLS = {"bbox": ("obj", 0.0), "visib": ("visib", 0.0), "detector": ("visib", 0.1)}
# "crop": the bbox protocol's boxes without K, as from a client that posts a crop or has no intrinsics: the engine
# then answers in the crop's frame (no translation, the solve in a virtual camera). Each protocol answered without
# K names the protocol whose boxes it uses.
WITHOUT_K = {"crop": "bbox"}
# The paper protocol's crop side in object diameters: LM-O's 200 mm square is 0.76-1.96 diameters of its objects
# (102-262 mm), about 1.2 at their median; the synthetic objects come in every size, so their square scales.
PAPER_BOX_DIAMETERS = 1.2
# Camera distance in object diameters: at the default the object spans 108-346 px of the 480 px image; "far"
# (8-20 diameters, 43-108 px) is nearer the size LM-O's objects have in its 640 × 480 frames.
DISTANCE_RANGES = {"default": QUERY_DISTANCES, "far": (8.0, 20.0)}


@dataclass(frozen=True)
class Occlusion:
    """How query images are occluded: the share of images given occluders, the most of the silhouette they
    may cover, and how many polygons (fewest, most) each such image gets (``data.add_occluders``)."""

    share: float
    max_fraction: float
    polygons: tuple[int, int]


# "default" is the training recipe's occlusion (the share of images occluded, the polygons, the most of the
# silhouette covered: the Occlusion fields); "heavy" covers objects that stay at least half visible, as
# ``posebank eval``'s default ``--min-visib 0.5`` admits.
OCCLUSION_LEVELS = {"default": Occlusion(0.6, MAX_OCCLUDED_FRACTION, (1, 2)), "heavy": Occlusion(0.8, 0.5, (2, 4))}


@dataclass
class SyntheticQueries:
    """One object's rendered queries: images (N, S, S, 3) uint8, K (3, 3), GT R (N, 3, 3) and t (N, 3) mm,
    amodal and visible silhouette boxes (N, 4)."""

    images: np.ndarray
    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray
    boxes_obj: np.ndarray
    boxes_visib: np.ndarray

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **self.__dict__)

    @classmethod
    def load(cls, path: Path) -> SyntheticQueries:
        with np.load(path) as data:
            return cls(**{key: data[key] for key in data.files})


def render_queries(mesh, count: int, seed: int, worker, backgrounds: BackgroundSource,
                   size: int = IMAGE_SIZE, upright: bool = False,
                   distances: tuple[float, float] = QUERY_DISTANCES,
                   occlusion: Occlusion = OCCLUSION_LEVELS["default"]) -> SyntheticQueries:
    """``count`` full query images of ``mesh`` (see the module docstring); deterministic for a seed.
    ``upright``: cameras above the object's equator only; ``distances``: the camera's distance range in object
    diameters (``sample_query_cameras``); ``occlusion``: how the images are occluded."""
    rng = np.random.default_rng(seed)
    cameras = sample_query_cameras(count, mesh.diameter_mm, size, rng, upright=upright, distances=distances)
    query_mesh = perturbed_appearance(mesh, rng)
    lights = [random_light_rig(rng) for _ in range(count)]
    renders = worker.render_views(query_mesh, cameras.R_m2c, cameras.t_m2c_mm, cameras.K, size, size, lights=lights)
    images, boxes_obj, boxes_visib = [], [], []
    for render in renders:
        mask = render.mask
        lit = relight(render.rgb, mask, rng)
        background = backgrounds.sample(size, rng).astype(np.float32)
        image = np.where(mask[..., None], lit, background).astype(np.uint8)
        before = image.copy()
        if rng.random() < occlusion.share:
            add_occluders(image, mask, rng, backgrounds, occlusion.max_fraction, occlusion.polygons)
        visible = mask & np.all(image == before, axis=-1)
        images.append(photometric_jitter(image, rng))
        boxes_obj.append(mask_bbox(mask))
        boxes_visib.append(mask_bbox(visible if visible.any() else mask))
    return SyntheticQueries(np.stack(images), cameras.K, cameras.R_m2c, cameras.t_m2c_mm,
                            np.array(boxes_obj, np.float64), np.array(boxes_visib, np.float64))


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def split_sources(val_objects: int = 4) -> tuple[list, list]:
    """(train, val) object sources of ``model_export.data``'s default split."""
    config = DataConfig()
    return split_objects(training_object_sources(config.objects, config.seed), val_objects, config.seed)


def prepare(engine, count: int, cache_dir: Path, spec: TemplateSpec | Callable[[float], TemplateSpec],
            val_objects: int = 4,
            backend: str = "egl", sources: list | None = None, upright: bool = False,
            distances: tuple[float, float] = QUERY_DISTANCES,
            occlusion: Occlusion = OCCLUSION_LEVELS["default"]) -> dict[str, SyntheticQueries]:
    """Register the objects' banks in ``engine`` and return their queries (both cached); the objects are
    ``sources`` (``model_export.data.ObjectSource``), by default the split's validation objects.
    ``spec``: the template set, or a function of the object's diameter (mm) giving it. ``upright``: queries seen
    from above the object's equator only; ``distances``, ``occlusion``: see ``render_queries``."""
    if sources is None:
        sources = split_sources(val_objects)[1]
    workers = LazyRenderWorker(backend)  # no GL context when everything is cached
    backgrounds = BackgroundSource()
    queries = {}
    try:
        for source in sources:
            mesh = load_training_mesh(source)
            object_spec = spec if isinstance(spec, TemplateSpec) else spec(mesh.diameter_mm)
            bank_key = _key(source.name, engine.model.hash, object_spec.to_dict(), BANK_FORMAT_VERSION, RENDERER_VERSION)
            bank_path = cache_dir / f"bank-{bank_key}.npz"
            query_key = ((source.name, count, source.seed, IMAGE_SIZE, 1, RENDERER_VERSION)
                         + (("upright",) if upright else ())
                         + ((list(distances),) if tuple(distances) != QUERY_DISTANCES else ())
                         + ((asdict(occlusion),) if occlusion != OCCLUSION_LEVELS["default"] else ()))
            query_path = cache_dir / f"queries-{_key(*query_key)}.npz"
            if bank_path.is_file():
                bank = load_bank(bank_path, engine.model.hash)
            else:
                bank, _ = engine.build_bank(mesh, object_spec, workers())
                save_bank(bank_path, bank)
            engine.add_bank(source.name, source.name, bank)
            if query_path.is_file():
                queries[source.name] = SyntheticQueries.load(query_path)
            else:
                queries[source.name] = render_queries(mesh, count, source.seed + 1, workers(), backgrounds,
                                                      upright=upright, distances=distances, occlusion=occlusion)
                queries[source.name].save(query_path)
    finally:
        workers.close()
    return queries


def answer_error_deg(R_answer: np.ndarray, R_true: np.ndarray, K: np.ndarray, crop_centre: np.ndarray,
                     with_k: bool) -> float:
    """Rotation error (degrees) of an answer to a camera-frame truth; an answer given without K is in the crop's
    frame (a camera looking through ``crop_centre``), so it is turned into the camera's first."""
    if not with_k:
        R_answer = ray_alignment_rotation(K, crop_centre).T @ R_answer
    return float(geodesic_deg(R_answer, R_true))


def run_protocol(engine, queries: dict[str, SyntheticQueries], box_kind: str, jitter: float,
                 seed: int = 0, with_k: bool = True) -> dict:
    """Class-and-pose Acc15, class accuracy, median rotation error, translation error (right-class answers:
    median in % of the object's diameter, the share of all queries within 10 % of it, and the median signed
    depth error, + too far) and engine time of one protocol. Without K, the answer (in the crop's frame) is
    judged turned into the camera's, and there is no translation."""
    rng = np.random.default_rng(seed)
    errors, right_class, times, t_errors, t_close, depth_errors = [], [], [], [], [], []
    for name, q in queries.items():
        boxes = q.boxes_obj if box_kind == "obj" else q.boxes_visib
        diameter = float(engine.templates(name).meta["diameter_mm"])
        for i in range(len(q.images)):
            box = jitter_box(boxes[i], jitter, rng)
            started = time.perf_counter()
            estimate = engine.estimate(q.images[i], bbox=box, K=q.K if with_k else None)
            times.append(time.perf_counter() - started)
            best = estimate.best
            right_class.append(best.object_id == name)
            errors.append(answer_error_deg(best.R_m2c, q.R_m2c[i], q.K, estimate.crop_centre, with_k))
            if best.translation_mm is None:
                continue
            t_error = 100 * float(np.linalg.norm(best.translation_mm - q.t_m2c_mm[i])) / diameter
            if best.object_id == name:
                t_errors.append(t_error)
                depth_errors.append(100 * float(best.translation_mm[2] - q.t_m2c_mm[i, 2]) / diameter)
            t_close.append(best.object_id == name and t_error < 10)
    errors_arr, right = np.array(errors), np.array(right_class)
    return {"queries": len(errors), "acc15": round(100 * float(np.mean(right & (errors_arr < 15))), 1),
            "class": round(100 * float(right.mean()), 1),
            "median_deg": round(float(np.median(errors_arr[right])) if right.any() else float("nan"), 1),
            "t_median_pct_diameter": round(float(np.median(t_errors)) if t_errors else float("nan"), 1),
            "t_within_10pct": round(100 * float(np.mean(t_close)), 1) if t_close else float("nan"),
            "depth_bias_pct_diameter": round(float(np.median(depth_errors)) if depth_errors else float("nan"), 1),
            "engine_ms_p50": round(1e3 * float(np.median(times)), 1)}


def paper_spec(settings: Settings, diameter_mm: float) -> TemplateSpec:
    """The paper protocol's template set for an object of ``diameter_mm``: its metric crop ``PAPER_BOX_DIAMETERS``
    diameters, as the queries' crop."""
    return replace(template_spec("paper", settings), metric_crop_mm=PAPER_BOX_DIAMETERS * diameter_mm)


def run_paper_protocol(engine, queries: dict[str, SyntheticQueries]) -> dict:
    """``posebank eval``'s paper protocol on the queries: each one's ground-truth-pose crop of
    ``PAPER_BOX_DIAMETERS`` diameters, no box, no K; class-and-viewpoint Acc15, class accuracy, median viewpoint
    error (right class) and engine time."""
    errors, right_class, times = [], [], []
    for name, q in queries.items():
        box_mm = PAPER_BOX_DIAMETERS * float(engine.templates(name).meta["diameter_mm"])
        for i in range(len(q.images)):
            crop = gt_pose_crop(q.images[i], q.K, q.R_m2c[i], q.t_m2c_mm[i], engine.model.input_size, box_mm)
            started = time.perf_counter()
            best = engine.estimate(crop, bbox=None, K=None).best
            times.append(time.perf_counter() - started)
            right_class.append(best.object_id == name)
            errors.append(viewpoint_error_deg(template_view_direction(best.R_m2c),
                                              pose_view_direction(q.R_m2c[i], q.t_m2c_mm[i])))
    errors_arr, right = np.array(errors), np.array(right_class)
    return {"queries": len(errors), "acc15": round(100 * float(np.mean(right & (errors_arr < 15))), 1),
            "class": round(100 * float(right.mean()), 1),
            "median_deg": round(float(np.median(errors_arr[right])) if right.any() else float("nan"), 1),
            "engine_ms_p50": round(1e3 * float(np.median(times)), 1)}


def _setting_value(text: str):
    """A ``--set`` value: JSON where it parses (``[1.0, 1.2]``, ``0.5``), else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--queries", type=int, default=60, help="queries per validation object")
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--protocols", default="bbox,visib,detector",
                        help=f"comma-separated, of {', '.join([*PROTOCOLS, *WITHOUT_K])} ({', '.join(WITHOUT_K)}: "
                             "without K)")
    parser.add_argument("--upright", action="store_true",
                        help="queries seen from above the object's equator only (an object standing on its base)")
    parser.add_argument("--distances", choices=sorted(DISTANCE_RANGES), default="default",
                        help="camera distance range: default (2.5-8 object diameters) or far (8-20: objects of "
                             "43-108 px, nearer LM-O's sizes)")
    parser.add_argument("--occlusion", choices=sorted(OCCLUSION_LEVELS), default="default",
                        help="how the query images are occluded: default (the training recipe's) or heavy (objects "
                             "at least half visible, up to 50 %% covered)")
    parser.add_argument("--paper", action="store_true",
                        help="the paper protocol instead (ground-truth-pose crops, no box or K, upright queries, the "
                             "paper's template set and engine settings); --protocols is then ignored")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="engine setting override (repeatable, JSON values), e.g. align_passes=0 or search_scales=[1.0]")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from service.inference.onnx_model import FeatureModel
    from service.pipeline import PoseEngine

    overrides = {name: _setting_value(value) for name, value in (item.split("=", 1) for item in args.set)}
    settings = engine_settings("paper", overrides=overrides) if args.paper else Settings(**overrides)
    model = FeatureModel.load(args.model, intra_threads=settings.ort_intra_threads,
                              inter_threads=settings.ort_inter_threads)
    engine = PoseEngine(model, settings)
    spec: TemplateSpec | Callable[[float], TemplateSpec] = TemplateSpec(
        views=settings.views, inplane_step_deg=settings.inplane_step_deg, render_size=settings.render_size,
        crop_margin=settings.crop_margin)
    if args.paper:
        spec, args.upright = (lambda diameter: paper_spec(settings, diameter)), True
    queries = prepare(engine, args.queries, args.cache_dir, spec, backend=settings.render_backend,
                      upright=args.upright, distances=DISTANCE_RANGES[args.distances],
                      occlusion=OCCLUSION_LEVELS[args.occlusion])
    label = (f"{overrides or 'defaults'}{', paper protocol' if args.paper else ''}"
             f"{', upright queries' if args.upright else ''}"
             f"{', far cameras' if args.distances == 'far' else ''}"
             f"{', heavy occlusion' if args.occlusion == 'heavy' else ''}")
    print(f"| protocol | queries | Acc15 % | class % | median deg | t median % d | t < 0.1 d % | depth bias % d | "
          f"engine p50 ms |  ({label})")
    if args.paper:
        r = run_paper_protocol(engine, queries)
        print(f"| paper | {r['queries']} | {r['acc15']} | {r['class']} | {r['median_deg']} | – | – | – | "
              f"{r['engine_ms_p50']} |", flush=True)
        return 0
    for name in args.protocols.split(","):
        box_kind, jitter = PROTOCOLS[WITHOUT_K.get(name, name)]
        r = run_protocol(engine, queries, box_kind, jitter, with_k=name not in WITHOUT_K)
        print(f"| {name} | {r['queries']} | {r['acc15']} | {r['class']} | {r['median_deg']} | "
              f"{r['t_median_pct_diameter']} | {r['t_within_10pct']} | {r['depth_bias_pct_diameter']} | "
              f"{r['engine_ms_p50']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
