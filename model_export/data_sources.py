"""Where the training data come from: the training objects (pybullet's named meshes, procedural primitive
unions, random URDFs) and their appearance, the background images, and the guard that keeps the evaluation data
out of training."""

from __future__ import annotations

import io
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.engine.render.mesh import Mesh, load_mesh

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


def random_colour(rng: np.random.Generator) -> np.ndarray:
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
    colours = np.stack([random_colour(rng) for _ in range(patches)])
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
    assert source.path is not None  # a named or random_urdfs mesh has its file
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
    visual: Any = tm.visual.to_color() if tm.visual.kind == "texture" else tm.visual  # type: ignore[union-attr]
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
