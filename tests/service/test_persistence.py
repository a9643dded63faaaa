"""Restarts: ready objects are served again with the same answer; interrupted builds fail; stale banks."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
from service_helpers import AUTH, assert_error, box_ply, cylinder_ply, png_bytes, register, sample_image, wait_status

from service.engine.match.bank import load_bank, save_bank
from service.engine.render.renderer import RENDERER_VERSION
from service.store.db import SCHEMA_VERSION, Database
from service.store.repository import INTERRUPTED_REASON, Repository

QUERY = {"image": ("c.png", png_bytes(sample_image()))}


def _pose(client):
    response = client.post("/pose", files=QUERY, data={"top_k": "2"})
    assert response.status_code == 200, response.text
    return response.json()


def test_restart_serves_the_same_objects_and_answer(app_factory, tmp_path):
    data_dir = tmp_path / "data"
    first = app_factory(data_dir=data_dir)
    box = register(first, box_ply(), "box")
    cylinder = register(first, cylinder_ply(), "cylinder")
    for created in (box, cylinder):
        assert wait_status(first, created["id"])["status"] == "ready"
    before = _pose(first)
    listing = first.get("/objects", headers=AUTH).json()
    first.__exit__(None, None, None)

    second = app_factory(data_dir=data_dir)
    assert second.get("/readyz").json()["objects_loaded"] == 2
    assert second.get("/objects", headers=AUTH).json() == listing
    after = _pose(second)
    assert after["object_id"] == before["object_id"]
    assert after["template_index"] == before["template_index"]
    assert np.allclose(after["score"], before["score"], atol=1e-5)
    assert np.allclose(after["rotation"]["matrix"], before["rotation"]["matrix"])
    assert [c["object_id"] for c in after["candidates"]] == [c["object_id"] for c in before["candidates"]]


def test_interrupted_job_is_failed_at_startup(app_factory, tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    repository = Repository(Database(data_dir / "posebank.sqlite3"))
    for object_id, state in (("a" * 32, "queued"), ("b" * 32, "rendering"), ("c" * 32, "embedding")):
        repository.create_object(object_id=object_id, job_id=object_id[::-1][:31] + "0", name=state,
                                 mesh_ext="ply", units=None, views="upper-0", inplane_step_deg=360.0)
        if state != "queued":
            repository.set_object_status(object_id=object_id, status=state, progress=0.3)
    repository.db.close()

    client = app_factory(data_dir=data_dir)
    objects = client.get("/objects", headers=AUTH).json()["objects"]
    assert [(o["status"], o["reason"]) for o in objects] == [("failed", INTERRUPTED_REASON)] * 3
    assert client.app.state.runtime.engine.object_ids == []
    assert_error(client.post("/pose", files=QUERY), 409, "no_objects")
    job = client.app.state.runtime.repository.get_job(job_id=objects[0]["job"])
    assert job.status == "failed" and job.reason == INTERRUPTED_REASON


def test_bank_from_another_model_is_stale_and_startup_survives(app_factory, tmp_path):
    data_dir = tmp_path / "data"
    first = app_factory(data_dir=data_dir)
    good = register(first, box_ply(), "good")
    other = register(first, cylinder_ply(), "other-model")
    for created in (good, other):
        assert wait_status(first, created["id"])["status"] == "ready"
    runtime = first.app.state.runtime
    bank_path = runtime.layout.bank_path(other["id"])
    first.__exit__(None, None, None)
    bank = load_bank(bank_path)
    bank.meta["model_hash"] = "0" * 64
    save_bank(bank_path, bank)
    runtime.layout.bank_path(good["id"])  # untouched

    second = app_factory(data_dir=data_dir)
    assert second.get("/readyz").status_code == 200
    stale = second.get(f"/objects/{other['id']}", headers=AUTH).json()
    assert stale["status"] == "stale" and "another feature model" in stale["reason"]
    assert second.app.state.runtime.engine.object_ids == [good["id"]]
    assert_error(second.post("/pose", files=QUERY, data={"object_ids": other["id"]}), 409, "object_not_ready")
    assert _pose(second)["object_id"] == good["id"]


def _one_object_registered_and_stopped(app_factory, data_dir):
    """Register one box, wait for it to be ready, stop the app; (created, the bank's path)."""
    first = app_factory(data_dir=data_dir)
    created = register(first, box_ply(), "box")
    assert wait_status(first, created["id"])["status"] == "ready"
    bank_path = first.app.state.runtime.layout.bank_path(created["id"])
    first.__exit__(None, None, None)
    return created, bank_path


def test_corrupt_bank_fails_that_object_only(app_factory, tmp_path):
    data_dir = tmp_path / "data"
    created, bank_path = _one_object_registered_and_stopped(app_factory, data_dir)
    bank_path.write_bytes(b"not an npz")

    second = app_factory(data_dir=data_dir)
    assert second.get("/readyz").status_code == 200
    info = second.get(f"/objects/{created['id']}", headers=AUTH).json()
    assert info["status"] == "failed" and "unreadable" in info["reason"]


def test_schema_version_recorded(tmp_path):
    db = Database(tmp_path / "x.sqlite3")
    assert db.user_version == SCHEMA_VERSION
    db.close()
    raw = sqlite3.connect(tmp_path / "x.sqlite3")
    assert {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type='table'")} >= {"objects", "jobs"}
    raw.close()
    assert json.dumps(SCHEMA_VERSION) == "2"


def test_a_version_1_database_is_migrated_and_keeps_its_rows(tmp_path):
    """A store written before mesh_info/warnings existed opens, gains the columns, and its objects read back
    with no mesh facts rather than failing."""
    from service.store.db import _SCHEMA_V1
    from service.store.repository import Repository

    path = tmp_path / "old.sqlite3"
    raw = sqlite3.connect(path)
    raw.executescript(f"BEGIN;{_SCHEMA_V1}PRAGMA user_version = 1;COMMIT;")
    raw.execute("INSERT INTO objects (id, name, status, progress, mesh_ext, units, views, inplane_step_deg,"
                " created_at, updated_at) VALUES ('a' , 'old', 'ready', 1, 'ply', NULL, 'upper-0', 90, 0, 0)")
    raw.commit()
    raw.close()
    db = Database(path)
    assert db.user_version == SCHEMA_VERSION
    record = Repository(db).get_object(object_id="a")
    assert record is not None and record.name == "old" and record.mesh_info is None and record.warnings is None
    db.close()


def test_bank_from_an_older_renderer_is_served_with_a_warning(app_factory, tmp_path, caplog):
    data_dir = tmp_path / "data"
    created, bank_path = _one_object_registered_and_stopped(app_factory, data_dir)
    bank = load_bank(bank_path)
    assert bank.meta["renderer_version"] == RENDERER_VERSION
    del bank.meta["renderer_version"]  # as banks built before the field existed (renderer version 1)
    save_bank(bank_path, bank)

    with caplog.at_level("WARNING", logger="service.runtime"):
        second = app_factory(data_dir=data_dir)
        assert second.get("/readyz").json()["objects_loaded"] == 1
    assert _pose(second)["object_id"] == created["id"]
    assert any(created["id"] in r.message and "older renderer" in r.message for r in caplog.records)
