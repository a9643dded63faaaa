"""Renderer and RenderWorker: geometry of masks and depth, colours, caching, threads, both backends."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh

from service.engine.checks import ShapeError
from service.engine.render import renderer as render_module
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import DEFAULT_RIG, LightRig, Renderer, RenderWorker, active_backend, clip_planes
from service.errors import RenderError

REPO_ROOT = Path(__file__).resolve().parents[4]
F = 500.0
WIDTH, HEIGHT = 320, 240  # not square, so a transposed image would show
K = np.array([[F, 0.0, 160.0], [0.0, F, 120.0], [0.0, 0.0, 1.0]])
# The backend is fixed per process: share whatever another test module already chose.
BACKEND = active_backend() or "egl"


def rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def as_mesh(tm: trimesh.Trimesh, file_type: str = "ply"):
    data = tm.export(file_type=file_type)
    return load_mesh(data.encode() if isinstance(data, str) else data, file_type=file_type, units="mm")


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(WIDTH, HEIGHT, BACKEND)
    yield r
    r.close()


@pytest.fixture(scope="module")
def cube():
    return as_mesh(trimesh.creation.box(extents=(100.0, 100.0, 100.0)))


@pytest.fixture(scope="module")
def sphere():
    return as_mesh(trimesh.creation.icosphere(subdivisions=4, radius=50.0))


def test_cube_front_face_mask_area_and_depth(renderer, cube):
    result = renderer.render(cube, np.eye(3), np.array([0.0, 0.0, 400.0]), K)
    assert result.rgb.shape == (HEIGHT, WIDTH, 3) and result.rgb.dtype == np.uint8
    assert result.depth.shape == (HEIGHT, WIDTH) and result.depth.dtype == np.float32
    assert result.mask.dtype == bool
    np.testing.assert_array_equal(result.mask, result.depth > 0)
    side_px = 100.0 * F / 350.0  # the front face, 350 mm away, is the silhouette
    assert result.mask.sum() == pytest.approx(side_px**2, rel=0.02)
    np.testing.assert_allclose(result.depth[result.mask], 350.0, atol=0.05)
    assert (result.rgb[~result.mask] == 0).all()
    assert result.rgb[result.mask].mean() > 60  # lit, not black


def test_rotated_cube_depth_range(renderer, cube):
    result = renderer.render(cube, rot_z(30) @ _rot_y(45), np.array([0.0, 0.0, 400.0]), K)
    depth = result.depth[result.mask]
    assert depth.min() == pytest.approx(400.0 - 50.0 * np.sqrt(2.0), abs=1.0)  # the front edge
    assert depth.max() < 400.0  # back faces are hidden


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_sphere_mask_area_matches_projected_disc(renderer, sphere):
    distance, radius = 400.0, 50.0
    result = renderer.render(sphere, np.eye(3), np.array([0.0, 0.0, distance]), K)
    disc_area = np.pi * F**2 * radius**2 / (distance**2 - radius**2)
    assert result.mask.sum() == pytest.approx(disc_area, rel=0.03)
    assert result.depth[result.mask].min() == pytest.approx(distance - radius, abs=0.5)


def test_principal_point_follows_opencv_pixel_centres(renderer, sphere):
    K_offset = K.copy()
    K_offset[0, 2], K_offset[1, 2] = 150.3, 110.7
    result = renderer.render(sphere, np.eye(3), np.array([0.0, 0.0, 400.0]), K_offset)
    rows, cols = np.nonzero(result.mask)
    assert cols.mean() == pytest.approx(150.3, abs=0.1)  # a half-pixel slip would be 0.5
    assert rows.mean() == pytest.approx(110.7, abs=0.1)


def test_camera_axes_are_opencv(renderer, sphere):
    result = renderer.render(sphere, np.eye(3), np.array([60.0, 40.0, 400.0]), K)
    rows, cols = np.nonzero(result.mask)
    assert cols.mean() == pytest.approx(160.0 + F * 60.0 / 400.0, abs=1.5)  # +x is right
    assert rows.mean() == pytest.approx(120.0 + F * 40.0 / 400.0, abs=1.5)  # +y is down


def test_rotation_is_applied_object_to_camera(renderer):
    bar = as_mesh(trimesh.creation.box(extents=(200.0, 40.0, 40.0)))  # long along model x
    for R, long_axis in ((np.eye(3), "cols"), (rot_z(90), "rows")):
        rows, cols = np.nonzero(renderer.render(bar, R, np.array([0.0, 0.0, 600.0]), K).mask)
        width, height = np.ptp(cols), np.ptp(rows)
        assert (width > 3 * height) if long_axis == "cols" else (height > 3 * width)


def test_far_object_renders_with_computed_clip_planes(renderer, sphere):
    result = renderer.render(sphere, np.eye(3), np.array([0.0, 0.0, 5000.0]), K)
    assert result.mask.sum() > 0
    assert result.depth[result.mask].min() == pytest.approx(4950.0, rel=1e-3)


def test_clip_planes_enclose_the_object():
    near, far = clip_planes(400.0, 87.0)
    assert 0 < near < 400.0 - 87.0 and far > 400.0 + 87.0
    near_inside, _ = clip_planes(10.0, 87.0)  # camera inside the bounding sphere
    assert near_inside > 0


def test_vertex_colours_show_in_rgb(renderer):
    red = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    red.visual.vertex_colors = np.tile([220, 20, 20, 255], (len(red.vertices), 1))
    result = renderer.render(as_mesh(red), np.eye(3), np.array([0.0, 0.0, 400.0]), K)
    r, g, b = result.rgb[result.mask].astype(float).mean(axis=0)
    assert r > 2 * g and r > 2 * b


def _quad(tmp_path, colour, kind: str):
    """A 100 mm square facing the camera, coloured ``colour`` (sRGB uint8) by vertex, by face or by texture."""
    if kind == "texture":
        from PIL import Image

        Image.fromarray(np.full((8, 8, 3), colour, dtype=np.uint8)).save(tmp_path / "skin.png")
        (tmp_path / "quad.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
        (tmp_path / "quad.obj").write_text(
            "mtllib quad.mtl\nusemtl skin\nv -50 -50 0\nv 50 -50 0\nv 50 50 0\nv -50 50 0\n"
            "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
        return load_mesh(tmp_path / "quad.obj")
    quad = trimesh.Trimesh(vertices=[[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]],
                           faces=[[0, 1, 2], [0, 2, 3]], process=False)
    if kind == "vertex":
        quad.visual.vertex_colors = np.tile([*colour, 255], (4, 1))
    else:
        quad.visual.face_colors = np.tile([*colour, 255], (2, 1))
    return as_mesh(quad)


@pytest.mark.parametrize("kind", ["vertex", "face", "texture"])
@pytest.mark.parametrize("colour", [(150, 55, 56), (42, 47, 46), (230, 200, 20)])
def test_stored_colours_come_out_as_stored_under_full_ambient_light(renderer, tmp_path, kind, colour):
    """Mesh colours are sRGB, as PLY/OBJ files and photographs store them: vertex and face colours must reach
    the image unchanged, as textures do (pyrender decodes textures from sRGB but not vertex colours, and
    encodes its output as sRGB), so that templates look like photographs of the object."""
    ambient_only = LightRig(1.0, ())
    result = renderer.render(_quad(tmp_path, colour, kind), np.eye(3), np.array([0.0, 0.0, 400.0]), K,
                             lights=ambient_only)
    assert result.mask.sum() > 1000
    # Textures: pyrender decodes them by the sRGB curve and encodes by a 2.2 power, a few levels apart in darks.
    tolerance = 8.0 if kind == "texture" else 1.5
    np.testing.assert_allclose(result.rgb[result.mask].astype(float).mean(axis=0), colour, atol=tolerance)


def test_untextured_mesh_renders_grey(renderer, sphere):
    result = renderer.render(sphere, np.eye(3), np.array([0.0, 0.0, 400.0]), K)
    r, g, b = result.rgb[result.mask].astype(float).mean(axis=0)
    assert r == pytest.approx(g, abs=1) and g == pytest.approx(b, abs=1) and r > 60


def test_texture_shows_in_rgb(renderer, tmp_path):
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), (20, 40, 230), dtype=np.uint8)).save(tmp_path / "skin.png")
    (tmp_path / "quad.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    (tmp_path / "quad.obj").write_text(
        "mtllib quad.mtl\nusemtl skin\nv -50 -50 0\nv 50 -50 0\nv 50 50 0\nv -50 50 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
    )
    quad = load_mesh(tmp_path / "quad.obj")
    result = renderer.render(quad, np.eye(3), np.array([0.0, 0.0, 400.0]), K)
    assert result.mask.sum() == pytest.approx((100.0 * F / 400.0) ** 2, rel=0.03)
    r, g, b = result.rgb[result.mask].astype(float).mean(axis=0)
    assert b > 2 * r and b > 1.5 * g


def test_pyrender_mesh_is_built_once_per_mesh(renderer, monkeypatch):
    built = []
    original = render_module._to_pyrender_mesh
    monkeypatch.setattr(render_module, "_to_pyrender_mesh", lambda mesh: built.append(mesh) or original(mesh))
    small = as_mesh(trimesh.creation.icosphere(subdivisions=2, radius=20.0))
    big = as_mesh(trimesh.creation.icosphere(subdivisions=2, radius=60.0))
    areas = {}
    for _ in range(3):
        for name, mesh in (("small", small), ("big", big)):
            areas.setdefault(name, set()).add(int(renderer.render(mesh, np.eye(3), np.array([0, 0, 400.0]), K).mask.sum()))
    assert built == [small, big]
    assert len(areas["small"]) == 1 and len(areas["big"]) == 1  # the other object is hidden each time
    assert max(areas["small"]) * 4 < max(areas["big"])


def test_bad_pose_shapes_are_rejected(renderer, cube):
    with pytest.raises(ShapeError, match="t_m2c_mm"):
        renderer.render(cube, np.eye(3), np.array([0.0, 400.0]), K)


# ---- RenderWorker --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def worker():
    w = RenderWorker(backend=BACKEND)
    yield w
    w.close()


def view_rotations(n: int) -> np.ndarray:
    return np.stack([rot_z(15.0 * i) @ _rot_y(10.0 * i) for i in range(n)])


def test_worker_renders_views_with_progress(worker, cube, renderer):
    seen = []
    rotations = view_rotations(5)
    results = worker.render_views(cube, rotations, np.array([0.0, 0.0, 400.0]), K, WIDTH, HEIGHT, progress=seen.append)
    assert len(results) == 5
    assert seen == [0.2, 0.4, 0.6, 0.8, 1.0]
    for R, result in zip(rotations, results):
        np.testing.assert_array_equal(result.mask, renderer.render(cube, R, np.array([0, 0, 400.0]), K).mask)


def test_worker_serves_two_threads(worker, cube, sphere):
    rotations = view_rotations(6)
    expected = {
        "cube": [r.mask.sum() for r in worker.render_views(cube, rotations, [0, 0, 400.0], K, WIDTH, HEIGHT)],
        "sphere": [r.mask.sum() for r in worker.render_views(sphere, rotations, [0, 0, 400.0], K, WIDTH, HEIGHT)],
    }
    got, errors = {}, []

    def call(name, mesh):
        try:
            got[name] = [r.mask.sum() for r in worker.render_views(mesh, rotations, [0, 0, 400.0], K, WIDTH, HEIGHT)]
        except Exception as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=call, args=item) for item in (("cube", cube), ("sphere", sphere))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not errors
    assert got == expected


def test_light_rigs_change_shading_not_geometry_and_the_default_comes_back(worker, sphere):
    from_the_left = LightRig(0.1, (((1.0, 0.0, -1.0), 3.0, (1.0, 1.0, 1.0)),))
    from_the_right = LightRig(0.1, (((-1.0, 0.0, -1.0), 3.0, (1.0, 1.0, 1.0)),))
    poses = view_rotations(1).repeat(4, axis=0)
    plain, left, right, default = worker.render_views(
        sphere, poses, [0, 0, 400.0], K, WIDTH, HEIGHT, lights=[None, from_the_left, from_the_right, DEFAULT_RIG])
    again = worker.render_views(sphere, poses[:1], [0, 0, 400.0], K, WIDTH, HEIGHT)[0]
    for result in (left, right, default, again):
        np.testing.assert_array_equal(result.mask, plain.mask)
    np.testing.assert_array_equal(default.rgb, plain.rgb)
    np.testing.assert_array_equal(again.rgb, plain.rgb)  # a rig applies to its own views only
    ys, xs = np.nonzero(plain.mask)
    centre = xs.mean()
    brightness = lambda r, side: r.rgb[ys[side], xs[side]].astype(float).mean()  # noqa: E731
    left_half, right_half = xs < centre, xs > centre
    # A light travelling towards +x (from the camera's left) brightens the sphere's left side.
    assert brightness(left, left_half) > brightness(left, right_half) + 20
    assert brightness(right, right_half) > brightness(right, left_half) + 20


def test_light_rigs_are_checked(worker, renderer, sphere):
    with pytest.raises(RenderError, match="light rigs for"):
        worker.render_views(sphere, view_rotations(2), [0, 0, 400.0], K, WIDTH, HEIGHT, lights=[DEFAULT_RIG])
    too_many = LightRig(0.2, tuple(((0.0, 0.0, -1.0), 1.0, (1.0, 1.0, 1.0)) for _ in range(9)))
    with pytest.raises(RenderError, match="at most"):
        renderer.render(sphere, np.eye(3), np.array([0.0, 0.0, 400.0]), K, too_many)


def test_worker_changes_size_between_jobs(worker, cube):
    small = worker.render_views(cube, view_rotations(1), [0, 0, 400.0], K / np.array([[2], [2], [1]]), 160, 120)
    big = worker.render_views(cube, view_rotations(1), [0, 0, 400.0], K, WIDTH, HEIGHT)
    assert small[0].rgb.shape == (120, 160, 3) and big[0].rgb.shape == (HEIGHT, WIDTH, 3)
    assert big[0].mask.sum() == pytest.approx(4 * small[0].mask.sum(), rel=0.05)


def test_worker_propagates_errors_and_keeps_working(worker, cube):
    with pytest.raises(AttributeError):
        worker.render_views(object(), view_rotations(2), [0, 0, 400.0], K, WIDTH, HEIGHT)
    with pytest.raises(ShapeError, match="R_m2c"):
        worker.render_views(cube, np.eye(3), [0, 0, 400.0], K, WIDTH, HEIGHT)
    assert len(worker.render_views(cube, view_rotations(2), [0, 0, 400.0], K, WIDTH, HEIGHT)) == 2


def test_closed_worker_refuses_jobs(cube):
    w = RenderWorker(backend=BACKEND)
    w.close()
    with pytest.raises(RenderError, match="closed"):
        w.render_views(cube, view_rotations(1), [0, 0, 400.0], K, WIDTH, HEIGHT)


def test_other_backend_in_this_process_is_refused():
    other = "osmesa" if active_backend() == "egl" else "egl"
    if active_backend() == "osmesa" and render_module._egl_fell_back:
        pytest.fail("EGL fell back to OSMesa in this process: EGL is broken on this machine")
    with pytest.raises(RenderError, match="already renders with"):
        Renderer(8, 8, other)


def test_unknown_backend_is_refused():
    with pytest.raises(RenderError, match="vulkan"):
        Renderer(8, 8, "vulkan")


# ---- both backends, one process each -------------------------------------------------------------

BACKEND_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, trimesh
    from service.engine.render.mesh import load_mesh
    from service.engine.render.renderer import RenderWorker, Renderer, active_backend
    from service.errors import RenderError

    backend = sys.argv[1]
    cube = load_mesh(trimesh.creation.box(extents=(100, 100, 100)).export(file_type="ply"), file_type="ply")
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    worker = RenderWorker(backend=backend, recycle_every=3)
    angles = np.deg2rad(np.arange(7) * 5.0)
    rotations = np.stack([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in angles])
    results = worker.render_views(cube, rotations, [0, 0, 400.0], K, 320, 240)
    worker.close()

    def rss_mb():
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmRSS:"))

    renderer = Renderer(320, 240, backend)  # no recycling: memory must stay flat on its own
    renderer.render(cube, rotations[0], [0, 0, 400.0], K)
    rss_before = rss_mb()
    for i in range(60):
        renderer.render(cube, rotations[i % 7], [0, 0, 400.0], K)
    rss_growth_mb = rss_mb() - rss_before
    renderer.close()
    try:
        Renderer(8, 8, "osmesa" if backend == "egl" else "egl")
        refused_other = False
    except RenderError:
        refused_other = True
    print(json.dumps({
        "active": active_backend(), "refused_other": refused_other,
        "areas": [int(r.mask.sum()) for r in results],
        "front_depth": float(results[0].depth[results[0].mask].mean()),
        "rgb_sum": [int(r.rgb.sum()) for r in results],
        "rss_growth_mb": rss_growth_mb,
    }))
""")


def run_backend(backend: str, prelude: str = "") -> dict:
    done = subprocess.run(
        [sys.executable, "-c", prelude + BACKEND_SCRIPT, backend],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def both_backends():
    return {backend: run_backend(backend) for backend in ("egl", "osmesa")}


@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_each_backend_renders_in_its_own_process(both_backends, backend):
    report = both_backends[backend]
    assert report["active"] == backend
    assert report["refused_other"]
    assert len(report["areas"]) == 7  # crosses two OSMesa recycles (every 3 views)
    assert report["areas"][0] == pytest.approx((100 * 500 / 350) ** 2, rel=0.02)
    assert report["front_depth"] == pytest.approx(350.0, abs=0.05)
    # pyrender's shader cache missed on every OSMesa render (~3 MB leaked each); 60 renders stay flat.
    assert report["rss_growth_mb"] < 30


def test_backends_agree(both_backends):
    assert both_backends["egl"]["areas"] == both_backends["osmesa"]["areas"]
    for a, b in zip(both_backends["egl"]["rgb_sum"], both_backends["osmesa"]["rgb_sum"]):
        assert a == pytest.approx(b, rel=0.01)


def test_egl_failure_falls_back_to_osmesa():
    prelude = "import service.engine.render.renderer as r; r._egl_probe_failure = lambda: 'simulated'\n"
    report = run_backend("egl", prelude)
    assert report["active"] == "osmesa"
