"""load_mesh: formats, units, centring, diameter, visuals and every bad-mesh error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from service.engine.render.mesh import UNTEXTURED_GREY, load_mesh
from service.errors import (
    EmptyMesh,
    MeshError,
    NonFiniteVertices,
    NotAMesh,
    TooManyFaces,
    UnsupportedMeshFormat,
    ZeroExtent,
)

SHARED_MODELS = Path(__file__).resolve().parents[4].parent / "shared/data/lmo_bop/models"
BOX_EXTENTS_MM = (100.0, 60.0, 40.0)
BOX_DIAMETER_MM = float(np.linalg.norm(BOX_EXTENTS_MM))
OFFSET = np.array([30.0, -20.0, 5.0])


def offset_box(scale: float = 1.0) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=np.array(BOX_EXTENTS_MM) * scale)
    box.apply_translation(OFFSET * scale)
    return box


def export_bytes(mesh: trimesh.Trimesh | trimesh.Scene, file_type: str) -> bytes:
    data = mesh.export(file_type=file_type)
    return data.encode() if isinstance(data, str) else data


def assert_centred(mesh: trimesh.Trimesh) -> None:
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)


@pytest.mark.parametrize("file_type", ["ply", "obj", "stl", "glb"])
def test_each_format_loads_from_bytes_centred_with_its_diameter(file_type):
    mesh = load_mesh(export_bytes(offset_box(), file_type), file_type=file_type)
    assert mesh.source_units == "mm"
    assert mesh.diameter_mm == pytest.approx(BOX_DIAMETER_MM, rel=1e-6)
    np.testing.assert_allclose(mesh.trimesh.extents, BOX_EXTENTS_MM, rtol=1e-6)
    assert_centred(mesh.trimesh)
    assert len(mesh.trimesh.faces) == 12
    assert mesh.name == "mesh"


def test_path_gives_format_and_name(tmp_path):
    path = tmp_path / "widget.STL"
    path.write_bytes(export_bytes(offset_box(), "stl"))
    mesh = load_mesh(path)
    assert mesh.name == "widget"
    assert mesh.diameter_mm == pytest.approx(BOX_DIAMETER_MM, rel=1e-6)
    assert load_mesh(str(path), name="custom").name == "custom"


def test_ply_bytes_are_recognised_without_file_type():
    assert load_mesh(export_bytes(offset_box(), "ply")).diameter_mm == pytest.approx(BOX_DIAMETER_MM)


def test_glb_scene_is_concatenated_with_node_transforms_applied():
    scene = trimesh.Scene()
    cube = trimesh.creation.box(extents=(10.0, 10.0, 10.0))
    scene.add_geometry(cube, node_name="left", transform=trimesh.transformations.translation_matrix([-50, 0, 0]))
    rotated_and_moved = trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1])
    rotated_and_moved[:3, 3] = [50, 0, 0]
    scene.add_geometry(cube, node_name="right", transform=rotated_and_moved)
    mesh = load_mesh(export_bytes(scene, "glb"), file_type="glb")
    assert len(mesh.trimesh.faces) == 24
    half_diagonal = 5.0 * np.sqrt(2.0)
    np.testing.assert_allclose(mesh.trimesh.extents, [100 + 5 + half_diagonal, 2 * half_diagonal, 10], rtol=1e-6)
    assert_centred(mesh.trimesh)


def test_ply_vertex_colours_are_kept():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    sphere.visual.vertex_colors = np.tile([200, 30, 10, 255], (len(sphere.vertices), 1))
    mesh = load_mesh(export_bytes(sphere, "ply"), file_type="ply")
    assert mesh.trimesh.visual.kind == "vertex"
    np.testing.assert_array_equal(mesh.trimesh.visual.vertex_colors[:, :3], np.tile([200, 30, 10], (len(sphere.vertices), 1)))


def srgb_encoded(linear_bytes) -> np.ndarray:
    """IEC 61966-2-1's encoding of 8-bit linear values, written out independently of the loader's table."""
    x = np.asarray(linear_bytes, dtype=np.float64) / 255
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)).astype(np.int64)


def box_scene(*parts) -> bytes:
    """A GLB of 40 mm boxes side by side, each with the visual ``part(box)`` makes."""
    scene = trimesh.Scene()
    for i, part in enumerate(parts):
        box = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
        box.visual = part(box)
        scene.add_geometry(box, node_name=f"part{i}", transform=trimesh.transformations.translation_matrix([60 * i, 0, 0]))
    return export_bytes(scene, "glb")


def base_colour(factor):
    return lambda box: trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(baseColorFactor=factor))


def vertex_colour(rgba):
    return lambda box: trimesh.visual.ColorVisuals(box, vertex_colors=np.tile(rgba, (len(box.vertices), 1)).astype(np.uint8))


def test_gltf_vertex_colours_are_linear_and_come_out_srgb_encoded():
    """glTF stores COLOR_0 as linear light; a Mesh holds sRGB (what PLY stores, and what the renderer decodes).
    The same bytes from a PLY are kept as they are."""
    stored = [51, 10, 128, 200]
    assert srgb_encoded(stored[:3]).tolist() == [124, 56, 188]
    glb = np.asarray(load_mesh(box_scene(vertex_colour(stored)), file_type="glb").trimesh.visual.vertex_colors)
    np.testing.assert_array_equal(glb, np.tile([124, 56, 188, 200], (len(glb), 1)))  # alpha is not a colour
    box = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    box.visual = vertex_colour(stored)(box)
    ply = np.asarray(load_mesh(export_bytes(box, "ply"), file_type="ply").trimesh.visual.vertex_colors)
    np.testing.assert_array_equal(ply, np.tile(stored, (len(ply), 1)))


def test_gltf_base_colour_is_encoded_alike_in_one_part_or_several():
    """A material's baseColorFactor is linear too; trimesh encodes it when it merges parts' materials but not
    for a single part, so the loader encodes each part's itself: one colour whatever the part count or mix."""
    blue, red = [0.2, 0.3, 0.5, 1.0], [0.8, 0.05, 0.05, 1.0]
    blue_srgb = srgb_encoded(np.round(np.array(blue[:3]) * 255)).tolist()
    red_srgb = srgb_encoded(np.round(np.array(red[:3]) * 255)).tolist()
    for parts, expected in (((base_colour(blue),), [blue_srgb]),
                            ((base_colour(blue), base_colour(red)), [blue_srgb, red_srgb]),
                            ((base_colour(blue), vertex_colour([204, 13, 13, 255])), [blue_srgb, red_srgb])):
        mesh = load_mesh(box_scene(*parts), file_type="glb")
        colours = np.unique(np.asarray(mesh.trimesh.visual.vertex_colors)[:, :3], axis=0)
        assert sorted(colours.tolist()) == sorted(expected), (len(parts), colours.tolist())
        assert mesh.coloured


def test_gltf_texture_is_kept_as_stored():
    """glTF textures are sRGB, like every image file: their texels are untouched."""
    quad = trimesh.Trimesh(vertices=[[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]],
                           faces=[[0, 1, 2], [0, 2, 3]], process=False)
    texels = np.zeros((4, 4, 3), dtype=np.uint8)
    texels[:2], texels[2:] = (20, 40, 220), (200, 180, 10)
    quad.visual = trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]],
                                                material=trimesh.visual.material.SimpleMaterial(image=Image.fromarray(texels)))
    mesh = load_mesh(export_bytes(quad, "glb"), file_type="glb")
    assert mesh.appearance == "texture"
    np.testing.assert_array_equal(np.asarray(mesh.trimesh.visual.material.image.convert("RGB")), texels)


def test_untextured_mesh_gets_uniform_grey():
    mesh = load_mesh(export_bytes(offset_box(), "stl"), file_type="stl")
    assert mesh.trimesh.visual.kind == "vertex"
    colours = mesh.trimesh.visual.vertex_colors
    np.testing.assert_array_equal(colours, np.tile(UNTEXTURED_GREY, (len(colours), 1)))


def write_textured_quad_obj(folder: Path, rgb=(20, 40, 220)) -> Path:
    """A 100 mm square in the z=0 plane, uv-mapped onto a solid-colour 4x4 PNG via an MTL file."""
    Image.fromarray(np.full((4, 4, 3), rgb, dtype=np.uint8)).save(folder / "skin.png")
    (folder / "quad.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    (folder / "quad.obj").write_text(
        "mtllib quad.mtl\nusemtl skin\n"
        "v -50 -50 0\nv 50 -50 0\nv 50 50 0\nv -50 50 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
    )
    return folder / "quad.obj"


def test_textured_obj_from_path_resolves_mtl_and_texture(tmp_path):
    mesh = load_mesh(write_textured_quad_obj(tmp_path))
    visual = mesh.trimesh.visual
    assert isinstance(visual, trimesh.visual.TextureVisuals)
    assert visual.material.image.size == (4, 4)
    assert np.asarray(visual.material.image.convert("RGB"))[0, 0].tolist() == [20, 40, 220]
    assert mesh.diameter_mm == pytest.approx(100 * np.sqrt(2))


def test_textured_obj_from_bytes_loads_without_its_texture_and_says_so(tmp_path):
    """Bytes never reach the disk for their references: the MTL beside the file is not read, the mesh gets the
    neutral grey, and the missing file and the missing colours are both reported."""
    mesh = load_mesh(write_textured_quad_obj(tmp_path).read_bytes(), file_type="obj")
    assert len(mesh.trimesh.faces) == 2
    colours = mesh.trimesh.visual.vertex_colors
    assert (colours == UNTEXTURED_GREY).all(), "an unresolved texture must come out the neutral grey"
    assert mesh.appearance == "uniform" and not mesh.coloured
    assert mesh.missing_files == ("quad.mtl",)
    warnings = mesh.warnings()
    assert any("quad.mtl" in w and ".zip" in w for w in warnings) and any("uniform grey" in w for w in warnings)


@pytest.mark.parametrize(("units", "scale"), [("mm", 1.0), ("cm", 10.0), ("m", 1000.0)])
def test_explicit_units_scale_to_millimetres(units, scale):
    mesh = load_mesh(export_bytes(offset_box(0.01), "ply"), file_type="ply", units=units)
    assert mesh.source_units == units
    assert mesh.diameter_mm == pytest.approx(BOX_DIAMETER_MM * 0.01 * scale, rel=1e-6)
    assert_centred(mesh.trimesh)


@pytest.mark.parametrize(("scale", "expected_units", "mm_per_unit"), [
    (0.001, "m", 1000.0),  # diameter 0.126 file units
    (0.02, "m", 1000.0),  # 2.52
    (0.03, "mm", 1.0),  # 3.78
    (1.0, "mm", 1.0),  # 126
])
def test_units_are_inferred_from_the_diameter(scale, expected_units, mm_per_unit):
    mesh = load_mesh(export_bytes(offset_box(scale), "ply"), file_type="ply")
    assert mesh.source_units == expected_units
    assert mesh.diameter_mm == pytest.approx(BOX_DIAMETER_MM * scale * mm_per_unit, rel=1e-6)
    assert_centred(mesh.trimesh)


def test_unit_inference_threshold_is_three_file_units():
    just_below = trimesh.creation.box(extents=(2.99, 0.0001, 0.0001))
    just_above = trimesh.creation.box(extents=(3.01, 0.0001, 0.0001))
    assert load_mesh(export_bytes(just_below, "ply"), file_type="ply").source_units == "m"
    assert load_mesh(export_bytes(just_above, "ply"), file_type="ply").source_units == "mm"


def test_unknown_units_value_is_rejected():
    with pytest.raises(ValueError, match="inch"):
        load_mesh(export_bytes(offset_box(), "ply"), file_type="ply", units="inch")


def test_dense_mesh_diameter_via_convex_hull_is_exact():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=50.0)  # 10242 vertices, antipodal pairs
    assert len(sphere.vertices) > 2000
    mesh = load_mesh(export_bytes(sphere, "ply"), file_type="ply")
    assert mesh.diameter_mm == pytest.approx(100.0, rel=1e-6)  # PLY stores float32


def test_flat_dense_mesh_diameter_survives_degenerate_hull():
    grid = trimesh.creation.box(extents=(1, 1, 1)).subdivide_to_size(0.03)
    flat = trimesh.Trimesh(np.c_[grid.vertices[:, :2] * 200.0, np.zeros(len(grid.vertices))], grid.faces, process=False)
    assert len(np.unique(flat.vertices, axis=0)) > 2000
    mesh = load_mesh(export_bytes(flat, "ply"), file_type="ply")
    assert mesh.diameter_mm == pytest.approx(200.0 * np.sqrt(2.0), rel=1e-9)


def test_real_lmo_mesh_matches_bop_diameter():
    info = json.loads((SHARED_MODELS / "models_info.json").read_text())
    mesh = load_mesh(SHARED_MODELS / "obj_000001.ply")
    assert mesh.source_units == "mm"
    assert mesh.diameter_mm == pytest.approx(info["1"]["diameter"], rel=0.01)
    assert_centred(mesh.trimesh)
    assert mesh.trimesh.visual.kind == "vertex"
    assert mesh.name == "obj_000001"


# ---- bad meshes ------------------------------------------------------------------------------

@pytest.mark.parametrize("file_type", ["ply", "obj", "stl", "glb", "gltf"])
def test_garbage_bytes_are_not_a_mesh(file_type):
    with pytest.raises(NotAMesh, match=file_type):
        load_mesh(bytes(range(256)) * 4, file_type=file_type)


def test_unsupported_extension(tmp_path):
    path = tmp_path / "model.fbx"
    path.write_bytes(b"whatever")
    with pytest.raises(UnsupportedMeshFormat, match="'fbx'.*ply"):
        load_mesh(path)


def test_unrecognisable_bytes_without_file_type():
    with pytest.raises(UnsupportedMeshFormat, match="file_type"):
        load_mesh(b"\x00\x01\x02 not a mesh")


def test_missing_file_is_not_a_mesh(tmp_path):
    with pytest.raises(NotAMesh, match="does not exist"):
        load_mesh(tmp_path / "absent.ply")


@pytest.mark.parametrize("data", [b"", b"   \n"])
def test_empty_data_is_empty_mesh(data):
    with pytest.raises(EmptyMesh, match="empty"):
        load_mesh(data, file_type="obj")


def test_point_cloud_is_empty_mesh():
    cloud = trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3)) * 100)
    with pytest.raises(EmptyMesh, match="0 faces"):
        load_mesh(export_bytes(cloud, "ply"), file_type="ply")


def test_vertices_without_faces_is_empty_mesh():
    with pytest.raises(EmptyMesh, match="0 faces"):
        load_mesh(b"v 0 0 0\nv 10 0 0\nv 0 10 0\n", file_type="obj")


def test_nan_vertices():
    with pytest.raises(NonFiniteVertices, match="1 of 3 vertices"):
        load_mesh(b"v nan 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 3\n", file_type="obj")


@pytest.mark.parametrize("vertices", [
    "v 0 0 0\nv 10 0 0\nv 20 0 0\n",  # collinear
    "v 5 5 5\nv 5 5 5\nv 5 5 5\n",  # coincident
])
def test_degenerate_faces_have_zero_extent(vertices):
    with pytest.raises(ZeroExtent, match="zero area"):
        load_mesh((vertices + "f 1 2 3\n").encode(), file_type="obj")


def test_too_many_faces_names_count_and_limit():
    sphere = trimesh.creation.icosphere(subdivisions=2)  # 320 faces
    with pytest.raises(TooManyFaces, match="320 faces; the limit is 100"):
        load_mesh(export_bytes(sphere, "stl"), file_type="stl", max_faces=100)


def test_mesh_errors_are_invalid_input_with_codes():
    with pytest.raises(MeshError) as caught:
        load_mesh(b"junk", file_type="ply")
    assert caught.value.code == "not_a_mesh"
    assert caught.value.http_status == 422
