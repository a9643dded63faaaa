"""Load a CAD mesh into the engine's frame: millimetres, centred at the bounding-box centre (BOP).

Formats: PLY, OBJ (+MTL and textures), STL, GLB/GLTF. A GLB/GLTF file is a scene: its geometry is
concatenated with the scene-graph transforms applied, visuals kept. Bytes are parsed with an
``ArchiveResolver`` (``service/engine/render/mesh_archive.py``): the files an OBJ or glTF references (MTL,
textures, buffers) come from the archive it was uploaded in (``load_mesh_upload`` with a ``.zip``), never
from the disk, and those that did not come are listed in ``Mesh.missing_files``.

Units rule (``Mesh.source_units``):
    * ``units`` given ("mm", "cm" or "m"): trusted as is.
    * otherwise inferred from the diameter in file units: below ``METRES_BELOW_DIAMETER`` (3 file
      units) the file is taken to be in metres, else in millimetres. Centimetres are never inferred;
      a 3 cm object in metres would be 0.03 (metres) and a 3 m object in mm would be 3000 (mm), so
      the rule only misreads objects under 3 mm or over 3 m, neither of which the engine targets.

Appearance (``Mesh.appearance``): ``texture`` (an image mapped by UVs), ``vertex_colors`` (several vertex or
face colours) or ``uniform`` (one colour, or none). Every mesh that brings no colour at all — an STL, a PLY
without colours, an OBJ whose MTL did not come with it (trimesh then gives a 2×2 grey placeholder) — gets the
same light grey (``UNTEXTURED_GREY``), so its templates still show the renderer's shading whatever the format.

Colour space: every colour a ``Mesh`` holds is sRGB-encoded, as PLY, OBJ/MTL and image files store theirs (the
renderer decodes them: ``render._to_pyrender_mesh``). glTF alone stores vertex colours (``COLOR_0``) and material
base colours (``baseColorFactor``) as linear light, its textures as sRGB (glTF 2.0, §3.9.2 and §3.7.2.1); trimesh
reads those numbers as they are, so a glTF's vertex and base colours are encoded to sRGB on loading.
"""

from __future__ import annotations

import io
import posixpath
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from service.engine.render.mesh_archive import ArchiveResolver, read_mesh_archive
from service.errors import (
    EmptyMesh,
    NonFiniteVertices,
    NotAMesh,
    TooManyFaces,
    UnsupportedMeshFormat,
    ZeroExtent,
)
from service.store.files import SUPPORTED_FORMATS

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
METRES_BELOW_DIAMETER = 3.0
UNTEXTURED_GREY = np.array([170, 170, 170, 255], dtype=np.uint8)
# Above this many (unique) vertices the exact all-pairs diameter is computed on the convex hull only.
_EXACT_DIAMETER_MAX_VERTICES = 2000
_PAIRWISE_CHUNK = 1024
_GLTF_FORMATS = ("glb", "gltf")


def _linear_to_srgb_table() -> np.ndarray:
    """(256,) uint8: the sRGB encoding (IEC 61966-2-1) of each 8-bit linear value."""
    linear = np.arange(256) / 255.0
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.round(encoded * 255).astype(np.uint8)


_LINEAR_TO_SRGB = _linear_to_srgb_table()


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
    units_inferred: bool = False
    appearance: str = "uniform"  # "texture" | "vertex_colors" | "uniform"
    coloured: bool = True  # False: the file brought no colour, the templates are UNTEXTURED_GREY
    missing_files: tuple[str, ...] = ()  # files the mesh references that did not come with it

    def info(self) -> dict:
        """What the service understood of the mesh, as the object's record reports it."""
        return {"units": self.source_units, "units_inferred": self.units_inferred,
                "extent_mm": [round(float(e), 3) for e in self.trimesh.extents],
                "diameter_mm": round(float(self.diameter_mm), 3), "faces": int(len(self.trimesh.faces)),
                "vertices": int(len(self.trimesh.vertices)), "appearance": self.appearance}

    def warnings(self) -> list[str]:
        """What a user should know before relying on this mesh's templates."""
        out = []
        if self.missing_files:
            out.append(f"the mesh references {', '.join(repr(f) for f in self.missing_files)}, which did not come "
                       f"with it, and was loaded without: upload a .zip holding the mesh and every file it references")
        if not self.coloured:
            out.append("the mesh has no texture or colours, so its templates are uniform grey (shape and shading "
                       "only) and will not match the object's colours in photographs; to supply them upload a PLY "
                       "with vertex colours, a GLB with its textures, or a .zip with the OBJ or glTF and its "
                       "MTL, .bin and texture files")
        if self.units_inferred:
            out.append(f"units were not given and were inferred as {self.source_units!r} (diameter "
                       f"{self.diameter_mm:.1f} mm); translations are only right if that is so: pass units if not")
        return out


def load_mesh(
    source: str | Path | bytes,
    file_type: str | None = None,
    units: str | None = None,
    max_faces: int = 1_000_000,
    name: str | None = None,
    resolver: ArchiveResolver | None = None,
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
        resolver: where the files an OBJ/glTF references come from; None = beside a path, nowhere for bytes.

    Returns:
        The Mesh, in millimetres, centred at its bounding-box centre.

    Raises:
        UnsupportedMeshFormat, NotAMesh, EmptyMesh, NonFiniteVertices, ZeroExtent, TooManyFaces
        (all ``MeshError``); ValueError for an unknown ``units`` value.
    """
    if units is not None and units not in MM_PER_UNIT:
        raise ValueError(f"units must be one of {sorted(MM_PER_UNIT)}, got {units!r}")
    fmt = _resolve_format(source, file_type)
    resolver = resolver if resolver is not None else (ArchiveResolver() if isinstance(source, bytes) else None)
    loaded = _parse(source, fmt, resolver)
    mesh = _to_single_trimesh(loaded, fmt)
    _validate(mesh, max_faces)

    diameter_file_units = _max_pairwise_distance(mesh.vertices)  # > 0: some face has area
    chosen_units = units or _infer_units(diameter_file_units)

    scale = MM_PER_UNIT[chosen_units]
    if scale != 1.0:
        mesh.apply_scale(scale)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    appearance, coloured = _ensure_visual(mesh)
    return Mesh(
        trimesh=mesh,
        diameter_mm=float(diameter_file_units * scale),
        source_units=chosen_units,
        name=name or (Path(source).stem if not isinstance(source, bytes) else "mesh"),
        units_inferred=units is None,
        appearance=appearance,
        coloured=coloured,
        missing_files=tuple(getattr(resolver, "missing", ())),
    )


def load_mesh_upload(data: bytes, file_type: str, units: str | None = None, max_faces: int = 1_000_000,
                     name: str | None = None, max_archive_bytes: int = 200 * 1024 * 1024) -> Mesh:
    """``load_mesh`` for an upload: one mesh file's bytes, or a ``.zip`` (``file_type`` "zip") of one mesh and
    the files it references, up to ``max_archive_bytes`` decompressed (``read_mesh_archive``). Nothing is read
    from the disk either way."""
    if file_type.lower().lstrip(".") != "zip":
        return load_mesh(data, file_type=file_type, units=units, max_faces=max_faces, name=name)
    archive = read_mesh_archive(data, max_archive_bytes)
    resolver = ArchiveResolver(archive.files, posixpath.dirname(archive.main))
    return load_mesh(archive.files[archive.main], file_type=archive.main_format, units=units, max_faces=max_faces,
                     name=name, resolver=resolver)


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


def _parse(source: str | Path | bytes, fmt: str, resolver: ArchiveResolver | None) -> trimesh.parent.Geometry:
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
        if resolver is not None:
            return trimesh.load(file_obj, file_type=fmt, process=False, resolver=resolver)
        return trimesh.load(file_obj, file_type=fmt, process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad input
        raise NotAMesh(f"could not parse the data as a {fmt} mesh: {type(exc).__name__}: {exc}") from exc


def _to_single_trimesh(loaded: trimesh.parent.Geometry, fmt: str) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise NotAMesh(f"the {fmt} data parsed to nothing: no geometry found")
        meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if fmt in _GLTF_FORMATS:
            for geometry in meshes:  # before concatenating, which may merge the materials into vertex colours
                _encode_gltf_colours(geometry)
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


def _encode_gltf_colours(mesh: trimesh.Trimesh) -> None:
    """sRGB-encode the linear colours trimesh read from a glTF (module docstring), in place: the vertex colours,
    and a PBR material's base colour where no texture is mapped, which becomes the mesh's vertex colour (as
    ``_ensure_visual`` would make it) so that concatenating parts cannot read it unencoded. Textures are sRGB
    already; alpha is not a colour."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.ColorVisuals):
        if visual.defined and visual.kind == "vertex":
            colours = np.array(visual.vertex_colors, dtype=np.uint8)
            colours[:, :3] = _LINEAR_TO_SRGB[colours[:, :3]]
            visual.vertex_colors = colours
    elif isinstance(visual, trimesh.visual.TextureVisuals) and _texture_image(visual) is None:
        factor = getattr(visual.material, "baseColorFactor", None)
        if factor is not None:
            _paint(mesh, _LINEAR_TO_SRGB[np.asarray(factor, dtype=np.uint8).reshape(-1)[:3]])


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


_TRIMESH_PLACEHOLDER_GREYS = (100, 102)  # the colours trimesh gives an OBJ whose material it could not find


def _is_placeholder(colour: np.ndarray) -> bool:
    rgb = np.asarray(colour, dtype=np.int64).reshape(-1)[:3]
    return bool(np.all(rgb == rgb[0]) and rgb[0] in _TRIMESH_PLACEHOLDER_GREYS)


def _ensure_visual(mesh: trimesh.Trimesh) -> tuple[str, bool]:
    """Classify the mesh's colours and give it ``UNTEXTURED_GREY`` where the file brought none.

    Returns (appearance, coloured): see the module docstring; ``coloured`` False when the grey was applied.
    """
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        image = _texture_image(visual)
        if image is None:  # a material without an image: its own colour (MTL Kd, glTF base colour)
            material = visual.material
            main = getattr(material, "main_color", None) if material is not None else None
            colour = np.asarray((102, 102, 102, 255) if main is None else main, dtype=np.uint8)
            _paint(mesh, colour)
        else:
            pixels = np.asarray(image.convert("RGB")).reshape(-1, 3)
            if len(pixels) and np.ptp(pixels, axis=0).max() > 0:
                # One material model whatever the format (an OBJ's Phong-like one or a glTF's PBR one), so the
                # same texture renders the same templates: the image alone, on a plain diffuse surface.
                mesh.visual = trimesh.visual.TextureVisuals(
                    uv=visual.uv, material=trimesh.visual.material.SimpleMaterial(image=image))
                return "texture", True
            colour = pixels[0] if len(pixels) else np.zeros(3, np.uint8)
        if _is_placeholder(colour):
            _paint(mesh, UNTEXTURED_GREY)
            return "uniform", False
        return "uniform", True
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.defined:
        colours = visual.vertex_colors if visual.kind == "vertex" else visual.face_colors
        distinct = len(np.unique(np.asarray(colours)[:, :3], axis=0))
        return ("vertex_colors" if distinct > 1 else "uniform"), True
    _paint(mesh, UNTEXTURED_GREY)
    return "uniform", False


def _paint(mesh: trimesh.Trimesh, colour: np.ndarray) -> None:
    """Give every vertex the RGB of ``colour`` (any alpha it has dropped: opaque)."""
    rgba = np.append(np.asarray(colour, dtype=np.uint8).reshape(-1)[:3], 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))


def _texture_image(visual: trimesh.visual.TextureVisuals):
    """The PIL image a texture visual maps by its UVs, or None (no UVs, no material, or no image)."""
    material = visual.material
    if material is None or visual.uv is None:
        return None
    image = getattr(material, "image", None)
    return image if image is not None else getattr(material, "baseColorTexture", None)
