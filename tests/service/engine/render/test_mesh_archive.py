"""Meshes as users bring them: a .zip of an OBJ with its MTL and texture, a GLB, a PLY with vertex colours, an
STL; what the service reports of each; archives that try to leave themselves or blow up."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from service.engine.render.mesh import UNTEXTURED_GREY, load_mesh, load_mesh_upload
from service.engine.render.mesh_archive import ArchiveResolver, read_mesh_archive
from service.errors import InvalidArchive

REPO = Path(__file__).resolve().parents[4]
LMO_MODELS = REPO.parent / "shared" / "data" / "lmo_bop" / "models"
DUCK_FILES = ("duck.obj", "duck.mtl", "duckCM.png")
LIMIT = 50 * 1024 * 1024


def duck_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def zip_bytes(members: dict[str, bytes], symlinks: tuple[str, ...] = ()) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            if name in symlinks:
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
            archive.writestr(info, data)
    return buffer.getvalue()


def duck_zip(folder: str = "duck/") -> bytes:
    return zip_bytes({folder + f: (duck_dir() / f).read_bytes() for f in DUCK_FILES})


def test_zipped_obj_brings_its_texture():
    mesh = load_mesh_upload(duck_zip(), "zip", units="m")
    assert mesh.appearance == "texture" and mesh.coloured and mesh.missing_files == ()
    assert isinstance(mesh.trimesh.visual, trimesh.visual.TextureVisuals)
    assert mesh.trimesh.visual.material.image.size == (512, 512)
    info = mesh.info()
    assert info["units"] == "m" and info["units_inferred"] is False
    assert info["diameter_mm"] == pytest.approx(mesh.diameter_mm, abs=1e-3) and 1500 < info["diameter_mm"] < 2500
    assert info["faces"] == len(mesh.trimesh.faces) > 0 and info["vertices"] > 0
    assert len(info["extent_mm"]) == 3 and max(info["extent_mm"]) <= info["diameter_mm"]
    assert mesh.warnings() == []


def test_the_obj_alone_is_grey_and_warned_about():
    mesh = load_mesh_upload((duck_dir() / "duck.obj").read_bytes(), "obj")
    assert mesh.appearance == "uniform" and not mesh.coloured and mesh.missing_files == ("duck.mtl",)
    assert (mesh.trimesh.visual.vertex_colors == UNTEXTURED_GREY).all()
    warnings = " ".join(mesh.warnings())
    assert "duck.mtl" in warnings and "uniform grey" in warnings and "inferred as 'm'" in warnings


def test_glb_brings_its_texture():
    glb = load_mesh(duck_dir() / "duck.obj").trimesh.export(file_type="glb")
    mesh = load_mesh_upload(glb, "glb", units="mm")
    assert mesh.appearance == "texture" and mesh.coloured


def test_lmo_ply_has_vertex_colours_and_stl_has_none():
    ply = load_mesh_upload((LMO_MODELS / "obj_000001.ply").read_bytes(), "ply")
    assert ply.appearance == "vertex_colors" and ply.coloured and ply.source_units == "mm" and ply.units_inferred
    stl = load_mesh_upload(trimesh.creation.box(extents=(40, 50, 60)).export(file_type="stl"), "stl", units="mm")
    assert stl.appearance == "uniform" and not stl.coloured
    assert stl.info()["extent_mm"] == pytest.approx([40, 50, 60])
    assert (stl.trimesh.visual.vertex_colors == UNTEXTURED_GREY).all()


def test_every_format_without_colours_gets_the_same_material():
    box = trimesh.creation.box(extents=(40, 50, 60))
    obj = box.export(file_type="obj").encode()
    colours = {fmt: load_mesh_upload(data, fmt, units="mm").trimesh.visual.vertex_colors[0].tolist()
               for fmt, data in (("stl", box.export(file_type="stl")), ("ply", box.export(file_type="ply")),
                                 ("obj", obj), ("glb", box.export(file_type="glb")))}
    assert all(c == UNTEXTURED_GREY.tolist() for c in colours.values()), colours


def test_zipped_obj_and_glb_templates_agree(worker):
    """The same textured duck as a zipped OBJ+MTL+PNG and as a GLB renders the same templates, up to rendering
    noise; the grey OBJ alone does not."""
    from service.engine.render.templates import TemplateSpec, iter_template_crops, render_setup

    zipped = load_mesh_upload(duck_zip(), "zip", units="m")
    glb = load_mesh_upload(zipped.trimesh.export(file_type="glb"), "glb", units="mm")
    grey = load_mesh_upload((duck_dir() / "duck.obj").read_bytes(), "obj", units="m")
    spec = TemplateSpec(views="upper-0", inplane_step_deg=360)
    setup = render_setup(spec, zipped.diameter_mm)

    def crops(mesh):
        renders = worker.render_views(mesh, setup.R_m2c, np.array([0.0, 0.0, setup.distance_mm]), setup.K,
                                              setup.size, setup.size)
        return np.concatenate([c.crops for _, c in iter_template_crops(renders, setup, spec)]).astype(np.float32)

    a, b, c = crops(zipped), crops(glb), crops(grey)
    assert np.abs(a - b).mean() < 2.0, np.abs(a - b).mean()
    assert np.abs(a - c).mean() > 10 * max(np.abs(a - b).mean(), 0.5)


@pytest.fixture(scope="module")
def worker():
    from service.engine.render.renderer import RenderWorker

    worker = RenderWorker(backend="egl")
    yield worker
    worker.close()


# ------------------------------------------------------------------------------------------ archive safety
@pytest.mark.parametrize("name", ["../evil.obj", "duck/../../evil.obj", "/etc/evil.obj", "C:/evil.obj",
                                  "..\\evil.obj"])
def test_members_that_leave_the_archive_are_refused(name):
    with pytest.raises(InvalidArchive):
        read_mesh_archive(zip_bytes({name: b"v 0 0 0\n"}), LIMIT)


def test_symlinks_are_refused():
    with pytest.raises(InvalidArchive, match="symbolic link"):
        read_mesh_archive(zip_bytes({"a.obj": b"v 0 0 0\n", "tex.png": b"/etc/passwd"}, symlinks=("tex.png",)),
                          LIMIT)


def test_bombs_and_crowds_are_refused_before_decompressing():
    bomb = zip_bytes({"a.obj": b"v 0 0 0\n", "huge.png": b"\0" * (4 * 1024 * 1024)})
    assert len(bomb) < 50_000  # compresses a thousandfold
    with pytest.raises(InvalidArchive, match="uncompressed"):
        read_mesh_archive(bomb, 1024 * 1024)
    with pytest.raises(InvalidArchive, match="files"):
        read_mesh_archive(zip_bytes({f"f{i}.png": b"x" for i in range(20)} | {"a.obj": b""}), LIMIT, max_members=10)


def test_a_member_that_inflates_past_its_declared_size_is_refused():
    data = bytearray(zip_bytes({"a.obj": b"v 0 0 0\n" * 1000}))
    # shrink the declared size in the central directory (and local header): the member now lies about it
    for signature, offset in ((b"PK\x01\x02", 24), (b"PK\x03\x04", 22)):
        at = data.find(signature)
        data[at + offset:at + offset + 4] = (100).to_bytes(4, "little")
    with pytest.raises(InvalidArchive):
        read_mesh_archive(bytes(data), LIMIT)


def test_not_a_zip_no_mesh_and_two_meshes():
    with pytest.raises(InvalidArchive, match="not a readable zip"):
        read_mesh_archive(b"PK\x03\x04 not really", LIMIT)
    with pytest.raises(InvalidArchive, match="no mesh"):
        read_mesh_archive(zip_bytes({"readme.txt": b"hi"}), LIMIT)
    with pytest.raises(InvalidArchive, match="2 mesh files"):
        read_mesh_archive(zip_bytes({"a.obj": b"", "b.stl": b""}), LIMIT)


def test_references_resolve_inside_the_archive_only():
    resolver = ArchiveResolver({"duck/duck.mtl": b"m", "duck/tex/a.png": b"p", "duck/b.png": b"1", "c/b.png": b"2"},
                               "duck")
    assert resolver.get("duck.mtl") == b"m" and resolver.get("tex/a.png") == b"p"
    assert resolver.get("C:\\exports\\a.png") == b"p"  # an exporter's absolute path: the one member of that name
    assert resolver.get("../c/b.png") == b"2"  # inside the archive, though outside the mesh's folder
    for outside in ("../secret.txt", "/etc/passwd", "../../etc/passwd", "/x/b.png"):  # b.png: two members
        with pytest.raises(KeyError):
            resolver.get(outside)
    assert resolver.missing == ["../secret.txt", "/etc/passwd", "../../etc/passwd", "/x/b.png"]


def test_references_outside_the_archive_are_not_read(tmp_path):
    """An MTL beside the upload on disk, a texture named by absolute path: neither is read."""
    (tmp_path / "duck.mtl").write_bytes((duck_dir() / "duck.mtl").read_bytes())
    (tmp_path / "secret.png").write_bytes((duck_dir() / "duckCM.png").read_bytes())
    obj = (duck_dir() / "duck.obj").read_bytes().replace(b"mtllib duck.mtl", b"mtllib ../duck.mtl")
    mesh = load_mesh_upload(zip_bytes({"duck.obj": obj}), "zip", units="m")
    assert mesh.missing_files == ("../duck.mtl",) and not mesh.coloured
    mtl = (duck_dir() / "duck.mtl").read_bytes().replace(b"duckCM.png", str(tmp_path / "secret.png").encode())
    mesh = load_mesh_upload(zip_bytes({"duck.obj": (duck_dir() / "duck.obj").read_bytes(), "duck.mtl": mtl}), "zip",
                            units="m")
    assert mesh.missing_files == (str(tmp_path / "secret.png"),)
    assert mesh.appearance == "uniform" and mesh.coloured  # the MTL's own colour (Kd), without the texture
    assert (mesh.trimesh.visual.vertex_colors[:, :3] == 163).all()  # Kd 0.64, what the templates show
