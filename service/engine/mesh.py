"""Load a CAD mesh into the engine's frame: millimetres, centred at the bounding-box centre (BOP).

Formats: PLY, OBJ (+MTL and textures), STL, GLB/GLTF. A GLB/GLTF file is a scene: its geometry is
concatenated with the scene-graph transforms applied, visuals kept. When an OBJ or GLTF arrives as
bytes, files it references (MTL, textures, buffers) cannot be resolved; it loads without them.

Units rule (``Mesh.source_units``):
    * ``units`` given ("mm", "cm" or "m"): trusted as is.
    * otherwise inferred from the diameter in file units: below ``METRES_BELOW_DIAMETER`` (3 file
      units) the file is taken to be in metres, else in millimetres. Centimetres are never inferred;
      a 3 cm object in metres would be 0.03 (metres) and a 3 m object in mm would be 3000 (mm), so
      the rule only misreads objects under 3 mm or over 3 m, neither of which the engine targets.

Meshes without colours or texture get a uniform grey (``UNTEXTURED_GREY``) so the renderer's shading
shows their shape.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from service.errors import (
    EmptyMesh,
    NonFiniteVertices,
    NotAMesh,
    TooManyFaces,
    UnsupportedMeshFormat,
    ZeroExtent,
)

SUPPORTED_FORMATS = ("ply", "obj", "stl", "glb", "gltf")
MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
METRES_BELOW_DIAMETER = 3.0
UNTEXTURED_GREY = np.array([170, 170, 170, 255], dtype=np.uint8)
# Above this many (unique) vertices the exact all-pairs diameter is computed on the convex hull only.
_EXACT_DIAMETER_MAX_VERTICES = 2000
_PAIRWISE_CHUNK = 1024


@dataclass(eq=False)
class Mesh:
    """A mesh ready for rendering.

    Attributes:
        trimesh: vertices in millimetres, centred at the bounding-box centre; visual (vertex/face
            colours or texture) kept.
        diameter_mm: maximum distance between two vertices, millimetres.
        source_units: "mm" | "cm" | "m", the unit of the source file, given or inferred.
        name: human-readable name (file stem unless given).
    """

    trimesh: trimesh.Trimesh
    diameter_mm: float
    source_units: str
    name: str


def load_mesh(
    source: str | Path | bytes,
    file_type: str | None = None,
    units: str | None = None,
    max_faces: int = 1_000_000,
    name: str | None = None,
) -> Mesh:
    """Load, validate, convert to millimetres and centre a mesh.

    Args:
        source: a file path, or the file's bytes (then ``file_type`` is needed unless it can be
            recognised from the content: PLY, GLB, ASCII STL).
        file_type: "ply" | "obj" | "stl" | "glb" | "gltf" (leading dot and case ignored); defaults to
            the path's suffix.
        units: "mm" | "cm" | "m" for the file's coordinates; None infers them (module docstring).
        max_faces: more faces than this raises TooManyFaces.
        name: defaults to the path's stem, or "mesh" for bytes.

    Returns:
        The Mesh, in millimetres, centred at its bounding-box centre.

    Raises:
        UnsupportedMeshFormat, NotAMesh, EmptyMesh, NonFiniteVertices, ZeroExtent, TooManyFaces
        (all ``MeshError``); ValueError for an unknown ``units`` value.
    """
    if units is not None and units not in MM_PER_UNIT:
        raise ValueError(f"units must be one of {sorted(MM_PER_UNIT)}, got {units!r}")
    fmt = _resolve_format(source, file_type)
    loaded = _parse(source, fmt)
    mesh = _to_single_trimesh(loaded, fmt)
    _validate(mesh, max_faces)

    diameter_file_units = _max_pairwise_distance(mesh.vertices)  # > 0: some face has area
    chosen_units = units or _infer_units(diameter_file_units)

    scale = MM_PER_UNIT[chosen_units]
    if scale != 1.0:
        mesh.apply_scale(scale)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    _ensure_visual(mesh)
    return Mesh(
        trimesh=mesh,
        diameter_mm=float(diameter_file_units * scale),
        source_units=chosen_units,
        name=name or (Path(source).stem if not isinstance(source, bytes) else "mesh"),
    )


def _infer_units(diameter_file_units: float) -> str:
    return "m" if diameter_file_units < METRES_BELOW_DIAMETER else "mm"


def _resolve_format(source: str | Path | bytes, file_type: str | None) -> str:
    if file_type is None:
        if isinstance(source, bytes):
            file_type = _sniff_format(source)
            if file_type is None:
                raise UnsupportedMeshFormat(
                    "mesh bytes came without a file_type and the content is not recognisable as "
                    f"PLY, GLB or ASCII STL; pass file_type, one of {list(SUPPORTED_FORMATS)}"
                )
        else:
            file_type = Path(source).suffix
    fmt = file_type.lower().lstrip(".")
    if fmt not in SUPPORTED_FORMATS:
        raise UnsupportedMeshFormat(
            f"mesh format {fmt!r} is not supported; supported formats are {list(SUPPORTED_FORMATS)}"
        )
    return fmt


def _sniff_format(data: bytes) -> str | None:
    head = data[:64].lstrip()
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"glTF"):
        return "glb"
    if head.startswith(b"solid"):
        return "stl"
    return None


def _parse(source: str | Path | bytes, fmt: str) -> trimesh.parent.Geometry:
    """Parse with trimesh; any failure inside trimesh means the content is not a mesh of that format."""
    if isinstance(source, bytes):
        if not source.strip():
            raise EmptyMesh(f"the {fmt} mesh data is empty (0 bytes of content)")
        file_obj: str | io.BytesIO = io.BytesIO(source)
    else:
        path = Path(source)
        if not path.is_file():
            raise NotAMesh(f"mesh file {str(path)!r} does not exist or is not a file")
        if path.stat().st_size == 0:
            raise EmptyMesh(f"mesh file {str(path)!r} is empty (0 bytes)")
        # A path (not an open file) lets trimesh resolve MTL files and textures next to it.
        file_obj = str(path)
    try:
        return trimesh.load(file_obj, file_type=fmt, process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad input
        raise NotAMesh(f"could not parse the data as a {fmt} mesh: {type(exc).__name__}: {exc}") from exc


def _to_single_trimesh(loaded: trimesh.parent.Geometry, fmt: str) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise NotAMesh(f"the {fmt} data parsed to nothing: no geometry found")
        meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not meshes:
            raise EmptyMesh(f"the {fmt} data holds geometry but no triangle faces (0 faces); a mesh needs >= 1")
        if len(meshes) == 1:
            return meshes[0]
        merged = trimesh.util.concatenate(meshes)
        assert isinstance(merged, trimesh.Trimesh)  # concatenating Trimeshes gives one
        return merged
    if isinstance(loaded, trimesh.Trimesh):
        if len(loaded.faces) == 0:
            raise EmptyMesh(f"the {fmt} mesh has 0 faces ({len(loaded.vertices)} vertices); a mesh needs >= 1")
        return loaded
    raise EmptyMesh(
        f"the {fmt} data is a {type(loaded).__name__}, not a triangle mesh (0 faces); a mesh needs >= 1 face"
    )


def _validate(mesh: trimesh.Trimesh, max_faces: int) -> None:
    if len(mesh.faces) > max_faces:
        raise TooManyFaces(f"mesh has {len(mesh.faces)} faces; the limit is {max_faces}")
    finite = np.isfinite(mesh.vertices).all(axis=1)
    if not finite.all():
        raise NonFiniteVertices(
            f"{int((~finite).sum())} of {finite.size} vertices have NaN/inf coordinates; all must be finite"
        )
    if not (mesh.area_faces > 0).any():
        raise ZeroExtent(
            f"all {len(mesh.faces)} faces have zero area (degenerate mesh: extent "
            f"{mesh.extents.tolist()}); at least one face must have area > 0"
        )


def _max_pairwise_distance(vertices: np.ndarray) -> float:
    """Largest distance between two of ``vertices`` (N, 3); exact (the farthest pair lies on the hull)."""
    points = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(points) > _EXACT_DIAMETER_MAX_VERTICES:
        points = _hull_points(points)
    best = 0.0
    for start in range(0, len(points), _PAIRWISE_CHUNK):
        block = points[start : start + _PAIRWISE_CHUNK]
        sq = ((block[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
        best = max(best, float(sq.max()))
    return float(np.sqrt(best))


def _hull_points(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        # Flat or otherwise degenerate point sets: joggled input still returns original indices.
        return points[ConvexHull(points, qhull_options="QJ").vertices]


def _ensure_visual(mesh: trimesh.Trimesh) -> None:
    """Give untextured meshes a uniform grey; textures without an image become their material colour."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and not _has_texture_image(visual):
        mesh.visual = visual.to_color()
        visual = mesh.visual
    if visual is None or visual.kind is None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(UNTEXTURED_GREY, (len(mesh.vertices), 1)))


def _has_texture_image(visual: trimesh.visual.TextureVisuals) -> bool:
    material = visual.material
    if material is None or visual.uv is None:
        return False
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    return image is not None
