"""Admin routes: auth, registration → ready → served, listing, template images, delete, bad meshes, queue."""

from __future__ import annotations

import io
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from service_helpers import (
    AUTH,
    SMALL_VIEWS,
    assert_error,
    box_ply,
    cylinder_ply,
    png_bytes,
    register,
    sample_image,
    wait_status,
)

from service.usecases.objects import COARSE_MESH_MAX_FACES


def test_admin_auth(app_factory):
    client = app_factory()
    assert_error(client.get("/objects"), 401, "unauthorized")
    assert client.get("/objects").headers["www-authenticate"] == "Bearer"
    assert_error(client.get("/objects", headers={"Authorization": "Basic dXNlcjpwYXNz"}), 401, "unauthorized")
    assert_error(client.get("/objects", headers={"Authorization": "Bearer wrong"}), 403, "forbidden")
    assert_error(client.post("/objects", headers={"Authorization": "Bearer wrong"}, data={"name": "x"},
                             files={"mesh": ("m.ply", box_ply())}), 403, "forbidden")
    assert_error(client.delete("/objects/" + "0" * 32), 401, "unauthorized")
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}


def test_admin_disabled_without_token(app_factory):
    client = app_factory(admin_token=None)
    error = assert_error(client.get("/objects", headers=AUTH), 403, "admin_disabled")
    assert "POSEBANK_ADMIN_TOKEN" in error["message"]


def test_register_serve_list_template_delete(app_factory):
    client = app_factory()
    runtime = client.app.state.runtime
    created = register(client, box_ply(), "box")
    assert set(created) == {"id", "job", "status", "mesh", "warnings"} and created["status"] == "queued"
    assert len(created["id"]) == 32 and int(created["id"], 16) >= 0
    info = wait_status(client, created["id"])
    assert info["status"] == "ready" and info["progress"] == 1.0 and info["reason"] is None
    assert info["template_count"] == 16 and info["views"] == "upper-0" and info["job"] == created["job"]

    # served at once, no restart
    pose = client.post("/pose", files={"image": ("c.png", png_bytes(sample_image()))})
    assert pose.status_code == 200 and pose.json()["object_id"] == created["id"], pose.text
    assert [o["id"] for o in client.get("/objects", headers=AUTH).json()["objects"]] == [created["id"]]

    png = client.get(f"/objects/{created['id']}/templates/3.png", headers=AUTH)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    template = np.asarray(Image.open(io.BytesIO(png.content)))
    assert template.shape == (224, 224, 3) and template.max() > 0
    assert_error(client.get(f"/objects/{created['id']}/templates/16.png", headers=AUTH), 404, "object_not_found")
    assert_error(client.get(f"/objects/{created['id']}/templates/-1.png", headers=AUTH), 404, "object_not_found")

    object_dir = runtime.layout.object_dir(created["id"])
    assert (object_dir / "mesh.ply").is_file() and (object_dir / "bank.npz").is_file()
    assert client.delete(f"/objects/{created['id']}", headers=AUTH).status_code == 204
    assert not object_dir.exists()
    assert_error(client.get(f"/objects/{created['id']}", headers=AUTH), 404, "object_not_found")
    assert_error(client.delete(f"/objects/{created['id']}", headers=AUTH), 404, "object_not_found")
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}
    assert_error(client.post("/pose", files={"image": ("c.png", png_bytes(sample_image()))}), 409, "no_objects")


def _mesh_upload(client, filename, content, **fields):
    return client.post("/objects", headers=AUTH, data={"name": "m", **SMALL_VIEWS, **fields},
                       files={"mesh": (filename, content)})


BAD_MESHES = {
    "unsupported extension": ("m.exe", box_ply(), {}, 422, "unsupported_mesh_format"),
    "no extension": ("mesh", box_ply(), {}, 422, "unsupported_mesh_format"),
    "path in filename": ("../../etc/passwd", box_ply(), {}, 422, "unsupported_mesh_format"),
    "empty file": ("m.ply", b"", {}, 422, "empty_mesh"),
    "garbage": ("m.ply", b"ply\nthis is not really a ply file\n" * 10, {}, 422, None),
    "garbage stl": ("m.stl", b"\x00\x01garbage" * 50, {}, 422, None),
    "bad views": ("m.ply", box_ply(), {"views": "sideways-9"}, 422, "invalid_input"),
    "bad units": ("m.ply", box_ply(), {"units": "furlong"}, 422, "validation_error"),
    "bad inplane": ("m.ply", box_ply(), {"inplane_step_deg": "0"}, 422, "validation_error"),
    "too many templates": ("m.ply", box_ply(), {"views": "full-4", "inplane_step_deg": "1"}, 422, "invalid_input"),
    "empty name": ("m.ply", box_ply(), {"name": ""}, 422, "validation_error"),
    "blank name": ("m.ply", box_ply(), {"name": " \t "}, 422, "invalid_input"),
    "views outside the pattern": ("m.ply", box_ply(), {"views": "upper-+2"}, 422, "invalid_input"),
    # counted, never allocated: np.arange(0, 360, 1e-9) alone would need 2.9 TB (and 5e-324 raised a 500)
    "tiny inplane step": ("m.ply", box_ply(), {"inplane_step_deg": "1e-9"}, 422, "invalid_input"),
    "subnormal inplane step": ("m.ply", box_ply(), {"inplane_step_deg": "5e-324"}, 422, "invalid_input"),
}


@pytest.mark.parametrize("case", list(BAD_MESHES))
def test_bad_mesh_upload_is_4xx_and_changes_nothing(app_factory, case, tmp_path):
    client = app_factory(data_dir=tmp_path / case.replace(" ", "_"))
    filename, content, fields, status, code = BAD_MESHES[case]
    error = assert_error(_mesh_upload(client, filename, content, **fields), status, code)
    if code is None:
        assert error["code"] in ("not_a_mesh", "empty_mesh", "invalid_mesh", "zero_extent"), error
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}
    assert list(client.app.state.runtime.layout.objects_dir.iterdir()) == []


def test_template_limit_names_the_count_and_the_setting(app_factory):
    client = app_factory(max_templates_per_object=1000)
    error = assert_error(_mesh_upload(client, "m.ply", box_ply(), views="full-1", inplane_step_deg="20"), 422,
                         "invalid_input")
    assert "2916 templates" in error["message"] and "1000" in error["message"]
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}
    created = _mesh_upload(client, "m.ply", box_ply(), views="full-1", inplane_step_deg="360")  # 162: fits
    assert created.status_code == 202, created.text


def test_mesh_over_size_limit_is_413(app_factory):
    client = app_factory(max_mesh_bytes=1000)
    mesh = cylinder_ply()
    assert len(mesh) > 1000
    assert_error(_mesh_upload(client, "m.ply", mesh), 413, "payload_too_large")
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}


def test_missing_mesh_field_is_validation_error(app_factory):
    client = app_factory()
    assert_error(client.post("/objects", headers=AUTH, data={"name": "x"}), 422, "validation_error")


def _block_builds(client) -> threading.Event:
    """Make the build worker wait on an event so jobs stay queued/running while the test looks."""
    runtime = client.app.state.runtime
    release = threading.Event()
    real_build = runtime.jobs._build

    def blocked(job, progress):
        release.wait(30)
        return real_build(job, progress)

    runtime.jobs._build = blocked
    return release


def test_job_queue_full_is_503_with_retry_after(app_factory):
    client = app_factory(job_queue_size=1)
    release = _block_builds(client)
    try:
        first = register(client, box_ply(), "running")   # taken by the worker, blocked
        wait_status(client, first["id"], statuses=("rendering",), timeout=10)
        second = register(client, box_ply(), "queued")   # fills the queue of 1
        response = _mesh_upload(client, "m.ply", box_ply())
        assert_error(response, 503, "job_queue_full")
        assert response.headers["retry-after"] == "1"
        assert {o["name"] for o in client.get("/objects", headers=AUTH).json()["objects"]} == {"running", "queued"}
        # deleting the queued object cancels its job: it is never built
        assert client.delete(f"/objects/{second['id']}", headers=AUTH).status_code == 204
    finally:
        release.set()
    assert wait_status(client, first["id"])["status"] == "ready"
    assert client.app.state.runtime.jobs.wait_idle(30)
    assert [o["id"] for o in client.get("/objects", headers=AUTH).json()["objects"]] == [first["id"]]
    assert client.app.state.runtime.engine.object_ids == [first["id"]]
    assert not client.app.state.runtime.layout.object_dir(second["id"]).exists()


def test_delete_while_building_cancels(app_factory):
    client = app_factory()
    release = _block_builds(client)
    created = register(client, box_ply(), "doomed")
    wait_status(client, created["id"], statuses=("rendering",), timeout=10)
    assert client.delete(f"/objects/{created['id']}", headers=AUTH).status_code == 204
    release.set()
    runtime = client.app.state.runtime
    assert runtime.jobs.wait_idle(60)
    assert runtime.engine.object_ids == []
    assert not runtime.layout.object_dir(created["id"]).exists()
    assert client.get("/objects", headers=AUTH).json() == {"objects": []}


def test_job_failure_reports_reason(app_factory):
    client = app_factory()
    runtime = client.app.state.runtime

    def failing(job, progress):
        progress("rendering", 0.5)
        raise RuntimeError("GL context lost")

    runtime.jobs._build = failing
    created = register(client, box_ply(), "unlucky")
    info = wait_status(client, created["id"])
    assert info["status"] == "failed" and "GL context lost" in info["reason"]
    assert runtime.engine.object_ids == []


def test_failure_to_mark_ready_withdraws_the_served_bank(app_factory):
    """An object is served before it is marked ready; if marking fails it must not stay served."""
    client = app_factory()
    runtime = client.app.state.runtime
    real = runtime.repository.set_object_status

    def refuse_ready(**kwargs):
        if kwargs.get("status") == "ready":
            raise OSError("disk full")
        return real(**kwargs)

    runtime.repository.set_object_status = refuse_ready
    created = register(client, box_ply(), "unlucky")
    info = wait_status(client, created["id"])
    assert info["status"] == "failed" and "disk full" in info["reason"]
    assert runtime.engine.object_ids == []
    assert_error(client.post("/pose", files={"image": ("c.png", png_bytes(sample_image()))}), 409, "no_objects")


def test_a_zipped_textured_obj_registers_and_reports_what_was_understood(app_factory):
    """The duck as its author ships it (OBJ + MTL + PNG, zipped): textured, units as given, its size in mm; the
    OBJ alone: the same geometry, grey, with the warnings in the 202 and in the record; a zip that climbs out
    of itself: a 422 with its code."""
    import zipfile

    import pybullet_data

    duck = Path(pybullet_data.getDataPath())
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in ("duck.obj", "duck.mtl", "duckCM.png"):
            archive.write(duck / name, f"duck/{name}")
    client = app_factory()
    created = register(client, buffer.getvalue(), "duck", filename="duck.zip", units="cm")
    assert created["warnings"] == []
    assert created["mesh"]["appearance"] == "texture" and created["mesh"]["units"] == "cm"
    assert created["mesh"]["units_inferred"] is False and 15 < created["mesh"]["diameter_mm"] < 25  # 1.93 cm
    info = wait_status(client, created["id"])
    assert info["status"] == "ready", info
    assert info["units"] == "cm" and info["mesh"] == created["mesh"] and info["warnings"] == []

    alone = register(client, (duck / "duck.obj").read_bytes(), "grey duck", filename="duck.obj")
    assert alone["mesh"]["appearance"] == "uniform" and alone["mesh"]["units_inferred"] is True
    assert len(alone["warnings"]) == 3 and "duck.mtl" in alone["warnings"][0]
    record = client.get(f"/objects/{alone['id']}", headers=AUTH).json()
    assert record["units"] == "m" and record["warnings"] == alone["warnings"]

    evil = io.BytesIO()
    with zipfile.ZipFile(evil, "w") as archive:
        archive.writestr("../duck.obj", (duck / "duck.obj").read_bytes())
    response = client.post("/objects", headers=AUTH, data={"name": "evil", **SMALL_VIEWS},
                           files={"mesh": ("evil.zip", evil.getvalue())})
    assert "'..'" in assert_error(response, 422, "invalid_archive")["message"]


def test_coarse_mesh_is_the_engine_frame_in_mm_and_bounded(app_factory):
    client = app_factory()
    # a 6 cm × 4 cm × 2 cm box in centimetres, off-centre: served in mm, centred at its bounding-box centre
    box = trimesh.creation.box(extents=(6.0, 4.0, 2.0))
    box.apply_translation((10.0, 0.0, 0.0))
    created = register(client, box.export(file_type="ply"), "box", units="cm")
    body = client.get(f"/objects/{created['id']}/coarse-mesh", headers=AUTH)  # any status: no wait for the build
    assert body.status_code == 200, body.text
    coarse = body.json()
    assert coarse["bounds_mm"] == [[-30.0, -20.0, -10.0], [30.0, 20.0, 10.0]]
    assert coarse["source_faces"] == 12 and coarse["cell_mm"] == 0 and len(coarse["faces"]) == 12
    assert np.allclose(np.abs(coarse["vertices_mm"]), [30.0, 20.0, 10.0])

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=40.0)  # 20,480 faces
    created = register(client, sphere.export(file_type="ply"), "ball", units="mm")
    coarse = client.get(f"/objects/{created['id']}/coarse-mesh", headers=AUTH).json()
    assert coarse["source_faces"] == 20480 and 0 < len(coarse["faces"]) <= COARSE_MESH_MAX_FACES
    assert coarse["cell_mm"] > 0 and np.abs(coarse["vertices_mm"]).max() <= 40.0

    assert_error(client.get(f"/objects/{'0' * 32}/coarse-mesh", headers=AUTH), 404, "object_not_found")
    assert_error(client.get(f"/objects/{created['id']}/coarse-mesh"), 401, "unauthorized")
