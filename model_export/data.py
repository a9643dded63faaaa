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
import io
import json
import logging
import math
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from service.engine.geometry.crop import mask_bbox, mask_to_grid, square_crop
from service.engine.geometry.rotations import geodesic_deg, ray_alignment_rotation
from service.engine.geometry.viewpoints import inplane_angles, template_rotations
from service.engine.render.mesh import Mesh, load_mesh
from service.engine.render.renderer import RENDERER_VERSION, LightRig
from service.engine.render.templates import TemplateSpec, inplane_crops, iter_template_crops, render_setup

log = logging.getLogger(__name__)

DATA_VERSION = 1
REPO_ROOT = Path(__file__).resolve().parents[1]
# The evaluation data (LM-O, T-LESS, demo queries) lives here; training must never read from it.
# POSEBANK_SHARED_DIR moves it (default: ``shared/`` beside the repository).
SHARED_ROOT = Path(os.environ.get("POSEBANK_SHARED_DIR", REPO_ROOT.parent / "shared")).resolve()

# pybullet_data meshes that are objects (not robots, planes or terrain), relative to pybullet_data.
NAMED_MESHES = (
    "duck.obj", "teddy2_VHACD_CHs.obj", "bunny.obj", "objects/mug.obj", "lego/lego.obj", "soccerball.obj",
    "torus/torus_textured.obj", "jenga/jenga.obj", "domino/domino.obj", "tray/tray_textured.obj",
    "racecar/meshes/cone.obj", "table_square/table.obj",
)
# Images shipped by installed packages, used as backgrounds and occluder fills (never as objects).
PYBULLET_IMAGES = (
    "checker_grid.jpg", "tex256.png", "uvmap.png", "laikago/laikago_tex.jpg", "racecar/meshes/wheel.jpg",
    "tray/tray.jpg", "table/table.png", "domino/domino.jpg", "quadruped/t-motor.jpg", "aliengo/meshes/aliengo.png",
    "colors16.png", "duckCM.png", "a1/meshes/trunk_A1.png", "franka_panda/meshes/visual/colors.png",
)
MATPLOTLIB_IMAGES = ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png", "logo2.png")
PROCEDURAL_SHARE = 0.25  # fraction of the objects that are procedural primitive unions
MAX_OCCLUDED_FRACTION = 0.3


class EvaluationDataError(RuntimeError):
    """A training input path points into the evaluation data."""


def assert_no_evaluation_data(path: str | Path) -> Path:
    """Return ``path`` resolved; raise if it lies under ``../shared`` (LM-O / T-LESS / demo data)."""
    resolved = Path(path).resolve()
    if resolved == SHARED_ROOT or SHARED_ROOT in resolved.parents:
        raise EvaluationDataError(f"training data must not read evaluation data, refused {str(resolved)!r}")
    return resolved


def pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def image_sources() -> list[Path]:
    """Background / occluder images shipped by pybullet_data and matplotlib (those that exist)."""
    import matplotlib

    sample_dir = Path(matplotlib.get_data_path()) / "sample_data"
    paths = [pybullet_data_dir() / p for p in PYBULLET_IMAGES] + [sample_dir / p for p in MATPLOTLIB_IMAGES]
    return [assert_no_evaluation_data(p) for p in paths if p.is_file()]


# ------------------------------------------------------------------------------------------------ objects
@dataclass(frozen=True)
class ObjectSource:
    """One training object: a pybullet_data mesh file (``path``) or a procedural union (``path`` None).
    ``seed`` drives its colours (and shape, when procedural)."""

    name: str
    path: str | None
    seed: int

    @property
    def procedural(self) -> bool:
        return self.path is None


def training_object_sources(count: int, seed: int = 0) -> list[ObjectSource]:
    """``count`` objects: every named pybullet mesh (while room), ~25 % procedural, the rest random_urdfs."""
    if count < 1:
        raise ValueError(f"need at least one training object, got {count}")
    rng = np.random.default_rng(seed)
    root = pybullet_data_dir()
    named = [p for p in NAMED_MESHES if (root / p).is_file()]
    random_urdfs = sorted(str(p.relative_to(root)) for p in (root / "random_urdfs").glob("*/*.obj"))
    procedural_count = max(1, int(round(count * PROCEDURAL_SHARE))) if count > 1 else 0
    named_count = min(len(named), max(0, (count - procedural_count) // 3))
    urdf_count = count - procedural_count - named_count
    chosen_urdfs = [random_urdfs[i] for i in sorted(rng.choice(len(random_urdfs), urdf_count, replace=False))]
    sources = [ObjectSource(Path(p).stem, p, int(rng.integers(2**31))) for p in named[:named_count]]
    sources += [ObjectSource(f"urdf-{Path(p).stem}", p, int(rng.integers(2**31))) for p in chosen_urdfs]
    sources += [ObjectSource(f"procedural-{i:02d}", None, int(rng.integers(2**31))) for i in range(procedural_count)]
    return sources


def split_objects(sources: list[ObjectSource], val_count: int, seed: int = 0) -> tuple[list, list]:
    """Split by object: validation objects are drawn from the random_urdfs and procedural ones (the named
    meshes, the most photo-like, stay in training). Returns (train, val)."""
    rng = np.random.default_rng(seed + 1)
    candidates = [i for i, s in enumerate(sources) if s.procedural or s.name.startswith("urdf-")]
    if val_count > len(candidates) or val_count >= len(sources):
        raise ValueError(f"cannot hold out {val_count} of {len(sources)} objects")
    val_index = set(rng.choice(candidates, val_count, replace=False).tolist()) if val_count else set()
    train = [s for i, s in enumerate(sources) if i not in val_index]
    val = [s for i, s in enumerate(sources) if i in val_index]
    return train, val


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """A random RGB colour, biased towards the muted colours of scanned objects."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0.1, 1.0) ** 0.7 * 255, rng.uniform(0.15, 1.0) * 255]]])
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64)


def colour_patches(vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(V, 3) positions → (V, 4) uint8 RGBA: 2-6 colour regions (nearest random centre under a random
    anisotropic metric), a smooth gradient and per-vertex noise, like the colour of a scanned object."""
    vertices = np.asarray(vertices, dtype=np.float64)
    extent = np.ptp(vertices, axis=0).max() or 1.0
    normalised = (vertices - vertices.mean(axis=0)) / extent
    patches = int(rng.integers(2, 7))
    centres = normalised[rng.choice(len(normalised), patches, replace=len(normalised) < patches)]
    metric = rng.uniform(0.3, 1.5, size=3)
    distances = (((normalised[:, None, :] - centres[None]) * metric) ** 2).sum(-1)
    colours = np.stack([_random_colour(rng) for _ in range(patches)])
    rgb = colours[distances.argmin(axis=1)]
    direction = rng.normal(size=3)
    gradient = normalised @ (direction / np.linalg.norm(direction))
    rgb = rgb * (1.0 + rng.uniform(0.0, 0.5) * gradient[:, None])
    rgb = rgb + rng.normal(0.0, rng.uniform(2.0, 12.0), size=rgb.shape)
    rgba = np.concatenate([np.clip(rgb, 0, 255), np.full((len(rgb), 1), 255.0)], axis=1)
    return rgba.astype(np.uint8)


def _has_colour_variation(mesh) -> bool:
    visual = mesh.visual
    if visual.kind == "texture":
        return True
    colours = visual.vertex_colors if visual.kind == "vertex" else visual.face_colors
    return bool(np.ptp(np.asarray(colours)[:, :3], axis=0).max() > 0)


def _paint(mesh: Mesh, rng: np.random.Generator, max_faces: int = 60_000) -> Mesh:
    """Subdivide (so colour regions get sharp enough edges) and give the mesh random colour patches."""
    import trimesh

    vertices, faces = mesh.trimesh.vertices, mesh.trimesh.faces
    max_edge = mesh.diameter_mm / 40.0
    for _ in range(6):
        edges = np.linalg.norm(vertices[faces[:, [1, 2, 0]]] - vertices[faces], axis=-1).max()
        if edges <= max_edge or 4 * len(faces) > max_faces:
            break
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    painted = trimesh.Trimesh(vertices, faces, vertex_colors=colour_patches(vertices, rng), process=False)
    return Mesh(trimesh=painted, diameter_mm=mesh.diameter_mm, source_units=mesh.source_units, name=mesh.name)


def procedural_mesh(seed: int) -> Mesh:
    """A union (concatenation) of 1-3 random primitives at random scales, rotations and offsets."""
    import trimesh
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    makers = [
        lambda: trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3)),
        lambda: trimesh.creation.cylinder(radius=rng.uniform(0.15, 0.5), height=rng.uniform(0.3, 1.2), sections=32),
        lambda: trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.4, 1.2), sections=32),
        lambda: trimesh.creation.capsule(radius=rng.uniform(0.1, 0.3), height=rng.uniform(0.3, 1.0), count=[16, 16]),
        lambda: trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.2, 0.5)),
        lambda: trimesh.creation.torus(major_radius=rng.uniform(0.3, 0.5), minor_radius=rng.uniform(0.06, 0.18)),
    ]
    parts = []
    for index in range(int(rng.integers(1, 4))):
        part = makers[int(rng.integers(len(makers)))]()
        part.apply_scale(rng.uniform(0.6, 1.4, 3))
        transform = np.eye(4)
        transform[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        transform[:3, 3] = rng.uniform(-0.35, 0.35, 3) if index else 0.0
        part.apply_transform(transform)
        parts.append(part)
    union = trimesh.util.concatenate(parts)
    union.apply_scale(100.0)  # ~10 cm objects, like LM
    buffer = io.BytesIO()
    union.export(buffer, file_type="ply")
    return load_mesh(buffer.getvalue(), file_type="ply", units="mm", name=f"procedural-{seed}")


def load_training_mesh(source: ObjectSource) -> Mesh:
    """Load (or build) one training object; meshes without colour variation get random colour patches."""
    rng = np.random.default_rng(source.seed)
    if source.procedural:
        return _paint(procedural_mesh(source.seed), rng)
    path = assert_no_evaluation_data(pybullet_data_dir() / source.path)
    mesh = load_mesh(path, name=source.name)
    return mesh if _has_colour_variation(mesh.trimesh) else _paint(mesh, rng)


def perturbed_appearance(mesh: Mesh, rng: np.random.Generator) -> Mesh:
    """The same geometry with its colours changed the way a photograph's differ from a scan's render.

    A scanned mesh's colours are the object's, but not exactly what a camera sees: white balance, exposure,
    baked-in shading and fine texture differ. Queries rendered from the template's own colours match them
    exactly, a cue no photograph offers. Here the colours (a texture is first sampled at the vertices, which
    also drops its finest detail) get a smooth multiplicative field over the surface (a few random sinusoids
    of the position, up to ±~35 %), a global tint and exposure, and partial desaturation.
    """
    import trimesh

    tm = mesh.trimesh
    visual = tm.visual.to_color() if tm.visual.kind == "texture" else tm.visual
    rgb = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
    if len(rgb) != len(tm.vertices):  # face colours only: nothing to perturb per vertex
        return mesh
    position = (tm.vertices - tm.vertices.mean(axis=0)) / max(mesh.diameter_mm, 1e-6)
    field = np.zeros((len(position), 3))
    for _ in range(4):
        frequency = rng.normal(size=3) * rng.uniform(1.0, 4.0) * 2 * np.pi
        field += rng.uniform(0.0, 0.12, 3) * np.sin(position @ frequency + rng.uniform(0, 2 * np.pi))[:, None]
    rgb = rgb * np.exp(field) * rng.uniform(0.8, 1.2, 3) * rng.uniform(0.75, 1.25)
    grey = rgb.mean(axis=1, keepdims=True)
    rgb = grey + (rgb - grey) * rng.uniform(0.5, 1.0)
    rgba = np.concatenate([np.clip(rgb, 0, 1) * 255, np.full((len(rgb), 1), 255.0)], axis=1).astype(np.uint8)
    recoloured = trimesh.Trimesh(tm.vertices, tm.faces, vertex_colors=rgba, process=False)
    return Mesh(trimesh=recoloured, diameter_mm=mesh.diameter_mm, source_units=mesh.source_units, name=mesh.name)


# ------------------------------------------------------------------------------------------------ queries
def random_rotations(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    from service.engine.geometry.rotations import quat_to_rotmat

    q = rng.normal(size=(count, 4))
    return quat_to_rotmat(q / np.linalg.norm(q, axis=1, keepdims=True))


@dataclass(frozen=True)
class QueryCamera:
    """Query intrinsics shared by one object's queries, and the per-query rotations and translations."""

    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray


QUERY_DISTANCES = (2.5, 8.0)  # camera distance range of query renders, in object diameters


def sample_query_cameras(count: int, diameter_mm: float, size: int, rng: np.random.Generator,
                         upright: bool = False, distances: tuple[float, float] = QUERY_DISTANCES) -> QueryCamera:
    """Random rotation, distance (uniform in ``distances`` diameters; the default 2.5-8: the object spans
    ~20-70 % of the image) and image position (origin anywhere that keeps the object inside), for ``count``
    queries of one object.

    ``upright`` keeps the camera above the object's equator (camera centre at object z > 0), as for an object
    standing on its base and seen from above; the rotation stays uniform over that half of SO(3).
    """
    focal = 0.45 * size * 4.0  # at 4 diameters the object spans ~45 % of the image
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    distance = diameter_mm * rng.uniform(distances[0], distances[1], count)
    span = focal * diameter_mm / distance / size  # object diameter as a fraction of the image side
    room = np.clip((1.0 - span) / 2 * 0.8, 0.0, None)
    offsets = rng.uniform(-1, 1, (count, 2)) * room[:, None] * size
    rays = np.concatenate([offsets / focal, np.ones((count, 1))], axis=1)
    t = rays / np.linalg.norm(rays, axis=1, keepdims=True) * distance[:, None]
    R = random_rotations(count, rng)
    if upright:
        # Camera centre in the object frame is -R^T t. Where it lies below the equator, turn the object 180°
        # about its x axis: R·Rx(180°) mirrors that centre's z, and right-multiplying by a fixed rotation
        # keeps the distribution uniform.
        below = np.einsum("nji,nj->ni", R, -t)[:, 2] < 0
        R[below] = R[below] @ np.diag([1.0, -1.0, -1.0])
    return QueryCamera(K, R, t)


def jitter_box(box: np.ndarray, rng: np.random.Generator, amount: float = 0.1) -> np.ndarray:
    """A detector-like box: centre shifted by up to ``amount`` × size, each side scaled by 1 ± amount."""
    x, y, w, h = np.asarray(box, dtype=np.float64)
    cx, cy = x + w / 2 + rng.uniform(-amount, amount) * w, y + h / 2 + rng.uniform(-amount, amount) * h
    w, h = w * rng.uniform(1 - amount, 1 + amount), h * rng.uniform(1 - amount, 1 + amount)
    return np.array([cx - w / 2, cy - h / 2, max(w, 1.0), max(h, 1.0)])


class BackgroundSource:
    """Random backgrounds and fills: procedural textures or random crops of the shipped sample images."""

    def __init__(self, images: list[Path] | None = None):
        from PIL import Image

        paths = image_sources() if images is None else [assert_no_evaluation_data(p) for p in images]
        self.images = [np.asarray(Image.open(p).convert("RGB")) for p in paths]

    def sample(self, size: int, rng: np.random.Generator) -> np.ndarray:
        """(size, size, 3) uint8."""
        kind = rng.choice(["noise", "gradient", "stripes", "shapes", "image", "image"])
        if kind == "image" and self.images:
            out = self._image_crop(size, rng)
        elif kind == "gradient":
            out = self._gradient(size, rng)
        elif kind == "stripes":
            out = self._stripes(size, rng)
        elif kind == "shapes":
            out = self._shapes(size, rng)
        else:
            out = self._noise(size, rng)
        if rng.random() < 0.3:  # blend two sources: more varied clutter
            other = self._shapes(size, rng) if rng.random() < 0.5 else self._noise(size, rng)
            alpha = rng.uniform(0.2, 0.6)
            out = (out * (1 - alpha) + other * alpha).astype(np.uint8)
        return out

    def _image_crop(self, size, rng):
        image = self.images[int(rng.integers(len(self.images)))]
        h, w = image.shape[:2]
        side = int(rng.uniform(0.2, 1.0) * min(h, w))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = np.rot90(image[y0 : y0 + side, x0 : x0 + side], int(rng.integers(4)))
        return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)

    @staticmethod
    def _noise(size, rng):
        out = np.zeros((size, size, 3))
        for octave in range(int(rng.integers(1, 5))):
            cells = int(2 ** rng.integers(1, 7))
            layer = rng.uniform(0, 255, (cells, cells, 3))
            out += cv2.resize(layer, (size, size), interpolation=cv2.INTER_CUBIC) / (octave + 1)
        out -= out.min()
        return (out / max(out.max(), 1e-6) * rng.uniform(120, 255)).astype(np.uint8)

    @staticmethod
    def _gradient(size, rng):
        a, b = _random_colour(rng), _random_colour(rng)
        angle = rng.uniform(0, 2 * np.pi)
        ys, xs = np.mgrid[0:size, 0:size] / size
        ramp = np.clip(np.cos(angle) * xs + np.sin(angle) * ys, 0, 1)[..., None]
        return (a * (1 - ramp) + b * ramp).astype(np.uint8)

    @staticmethod
    def _stripes(size, rng):
        a, b = _random_colour(rng), _random_colour(rng)
        angle, period = rng.uniform(0, np.pi), rng.uniform(4, size / 2)
        ys, xs = np.mgrid[0:size, 0:size]
        phase = (np.cos(angle) * xs + np.sin(angle) * ys) * 2 * np.pi / period
        wave = (np.sin(phase) > 0)[..., None] if rng.random() < 0.5 else (0.5 + 0.5 * np.sin(phase))[..., None]
        return (a * (1 - wave) + b * wave).astype(np.uint8)

    @staticmethod
    def _shapes(size, rng):
        out = np.empty((size, size, 3), np.uint8)
        out[:] = _random_colour(rng).astype(np.uint8)
        for _ in range(int(rng.integers(3, 15))):
            colour = tuple(int(c) for c in _random_colour(rng))
            if rng.random() < 0.5:
                centre = tuple(int(c) for c in rng.integers(0, size, 2))
                cv2.circle(out, centre, int(rng.integers(3, size // 3)), colour, -1)
            else:
                cv2.fillPoly(out, [random_polygon(rng, rng.uniform(0, size, 2), rng.uniform(5, size / 3))], colour)
        return out


def random_polygon(rng: np.random.Generator, centre: np.ndarray, radius: float) -> np.ndarray:
    """(n, 2) int32 vertices of a random star-shaped polygon with 3-8 vertices."""
    count = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = radius * rng.uniform(0.4, 1.0, count)
    points = centre + np.stack([np.cos(angles) * radii, np.sin(angles) * radii], axis=1)
    return np.round(points).astype(np.int32)


QUERY_LIGHTS = ("fixed", "random")
QUERY_APPEARANCES = ("same", "perturbed")


def random_light_rig(rng: np.random.Generator) -> LightRig:
    """A random camera-fixed rig (``LightRig`` axes: GL camera, −z = away from the camera): a key light
    from anywhere in front of the object, a weaker fill, sometimes a rim light from behind, slightly tinted,
    and a random ambient level — so the query's shading differs from its template's."""
    def direction(spread: float, z: float) -> tuple[float, float, float]:
        vector = np.array([rng.uniform(-spread, spread), rng.uniform(-spread, spread), z])
        return tuple(float(v) for v in vector / np.linalg.norm(vector))

    def tint() -> tuple[float, float, float]:
        colour = rng.uniform(0.8, 1.0, 3)
        return tuple(float(c) for c in colour / colour.max())

    lights = [(direction(1.5, -1.0), float(rng.uniform(1.0, 3.5)), tint()),
              (direction(2.0, -1.0), float(rng.uniform(0.0, 1.2)), tint())]
    if rng.random() < 0.3:
        lights.append((direction(1.0, 1.0), float(rng.uniform(0.3, 1.5)), tint()))
    return LightRig(float(rng.uniform(0.08, 0.45)), tuple(lights))


def relight(rgb: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Vary the object's lighting after rendering (the renderer's lights are fixed): gain, tint, gamma
    and a linear shading gradient across the silhouette. Returns float32 (H, W, 3) in 0..255."""
    out = rgb.astype(np.float32) / 255.0
    out = out ** rng.uniform(0.7, 1.4)
    out *= rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    ys, xs = np.nonzero(mask)
    if xs.size:
        radius = max(np.ptp(xs), np.ptp(ys), 1) / 2
        angle = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0 : rgb.shape[0], 0 : rgb.shape[1]]
        ramp = (np.cos(angle) * (xx - xs.mean()) + np.sin(angle) * (yy - ys.mean())) / radius
        out *= np.clip(1.0 + rng.uniform(0.0, 0.4) * ramp, 0.3, 1.7)[..., None].astype(np.float32)
    return np.clip(out * 255.0, 0, 255)


def add_occluders(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, fills: BackgroundSource,
                  max_fraction: float = MAX_OCCLUDED_FRACTION, polygons: tuple[int, int] = (1, 2)) -> float:
    """Paste ``polygons[0]``-``polygons[1]`` random polygons over the object (in place) covering at most
    ``max_fraction`` of its silhouette; returns the fraction covered."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return 0.0
    size = image.shape[0]
    area = xs.size
    covered = np.zeros(mask.shape, bool)
    for _ in range(int(rng.integers(polygons[0], polygons[1] + 1))):
        for _attempt in range(6):
            pick = int(rng.integers(xs.size))
            radius = math.sqrt(area) * rng.uniform(0.2, 0.6)
            shape = np.zeros(mask.shape, np.uint8)
            # Centre near a silhouette pixel, pushed outwards so occluders come in from the side.
            centre = np.array([xs[pick], ys[pick]]) + rng.normal(0, radius * 0.5, 2)
            cv2.fillPoly(shape, [random_polygon(rng, centre, radius)], 1)
            trial = covered | shape.astype(bool)
            if (trial & mask).sum() / area <= max_fraction:
                covered = trial
                fill = fills.sample(size, rng) if rng.random() < 0.6 else \
                    np.full_like(image, _random_colour(rng).astype(np.uint8))
                image[shape.astype(bool)] = fill[shape.astype(bool)]
                break
    return float((covered & mask).sum() / area)


def photometric_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Whole-image brightness / contrast / saturation jitter, blur and sensor noise; uint8 in and out."""
    out = image.astype(np.float32)
    if rng.random() < 0.8:
        mean = out.mean()
        out = (out - mean) * rng.uniform(0.6, 1.4) + mean * rng.uniform(0.7, 1.3)
        grey = out.mean(axis=2, keepdims=True)
        out = grey + (out - grey) * rng.uniform(0.5, 1.5)
    out = np.clip(out, 0, 255)
    if rng.random() < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.4, 1.6))
    if rng.random() < 0.4:
        out = out + rng.normal(0, rng.uniform(2, 10), out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


@dataclass
class QueryCrop:
    """One augmented query: the model-sized crop, its pose in the crop frame, and provenance."""

    crop: np.ndarray          # (S, S, 3) uint8
    R_crop: np.ndarray        # (3, 3) R_align(crop centre) @ R_m2c
    box: np.ndarray           # (4,) the jittered detector box in the query image
    occluded_fraction: float


def make_query(rgb: np.ndarray, mask: np.ndarray, K: np.ndarray, R_m2c: np.ndarray, rng: np.random.Generator,
               backgrounds: BackgroundSource, crop_size: int, margin: float) -> QueryCrop:
    """Augment one render into a detector-style query crop (see the module docstring)."""
    size = rgb.shape[0]
    lit = relight(rgb, mask, rng)
    background = backgrounds.sample(size, rng).astype(np.float32)
    # A slightly soft silhouette edge, like a real object against its surroundings.
    alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), rng.uniform(0.3, 1.0))[..., None]
    image = (lit * alpha + background * (1 - alpha)).astype(np.uint8)
    occluded = add_occluders(image, mask, rng, backgrounds) if rng.random() < 0.6 else 0.0
    image = photometric_jitter(image, rng)
    box = jitter_box(mask_bbox(mask), rng)
    crop, crop_box = square_crop(image, box, crop_size, margin)
    R_crop = ray_alignment_rotation(K, crop_box.centre) @ R_m2c
    return QueryCrop(crop, R_crop, box, occluded)


def nearest_template(R_query: np.ndarray, R_templates: np.ndarray) -> tuple[int, float]:
    """Index of the template nearest to ``R_query`` by geodesic angle (in-plane included), and the angle."""
    errors = geodesic_deg(R_templates, R_query[None])
    index = int(np.argmin(errors))
    return index, float(errors[index])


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

        outputs = [[] for _ in self.layer_shapes]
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
    crops, R_crop, occluded = [], [], []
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
            R_crop.append(query.R_crop)
            occluded.append(query.occluded_fraction)
    R_crop = np.stack(R_crop)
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
    template_crops = np.concatenate(template_crops)
    grid_masks = mask_to_grid(np.concatenate(template_masks), (config.grid, config.grid))
    return {"query_crops": np.stack(crops), "query_R": R_crop, "positive": positive, "error": error,
            "occluded": np.array(occluded), "template_crops": template_crops, "template_R": template_R,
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

    lists = {k: [] for k in ("query_object", "query_R", "positive", "error", "occluded", "template_object",
                             "template_R", "template_mask")}
    query_feats = [[] for _ in features.layer_shapes]
    template_feats = [[] for _ in features.layer_shapes]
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
    np.savez(out_dir / f"{prefix}_meta.npz", **{k: np.concatenate(v) for k, v in lists.items()})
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
    mode = "r" if mmap else None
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
