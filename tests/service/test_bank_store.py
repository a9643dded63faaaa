"""The S3 bank store (service/store/blobs.py) against moto's S3 server on loopback (real HTTP, boto3 as in
production): keys mirror the data folder, a publish is fetched whole by another replica's cache, a missing key
is an answer, an object's keys are removed together, a store outage is a 503 error that leaves no partial file;
and the settings refuse the combinations that make no sense."""

from __future__ import annotations

import shutil
import time
import uuid
from pathlib import Path

import boto3
import psycopg
import pytest
from botocore.exceptions import ClientError, EndpointConnectionError
from pydantic import ValidationError
from service_helpers import AUTH, assert_error, box_ply, free_port, png_bytes, register, sample_image, wait_status

from service.config import Settings
from service.errors import BankStoreUnavailable
from service.store.blobs import FolderStore, S3Store, open_store, parse_store_url
from service.store.files import DataLayout


def _store(tmp_path: Path, name: str, s3_bucket: dict) -> S3Store:
    return S3Store(DataLayout(tmp_path / name), s3_bucket["url"], endpoint_url=s3_bucket["endpoint"])


def _keys(s3_bucket: dict) -> list[str]:
    answer = s3_bucket["client"].list_objects_v2(Bucket=s3_bucket["bucket"])
    return sorted(item["Key"] for item in answer.get("Contents", []))


def _no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp")] if folder.exists() else True


def test_a_published_file_is_fetched_whole_into_another_replicas_cache(tmp_path, s3_bucket):
    builder, other = _store(tmp_path, "a", s3_bucket), _store(tmp_path, "b", s3_bucket)
    object_id = uuid.uuid4().hex
    bank = builder.layout.bank_path(object_id)
    bank.parent.mkdir(parents=True)
    data = bytes(range(256)) * 40_000  # 10 MB: past boto3's 8 MB multipart threshold
    bank.write_bytes(data)
    builder.check()
    builder.publish(bank)
    assert _keys(s3_bucket) == [f"posebank/objects/{object_id}/bank.npz"]

    cached = other.layout.bank_path(object_id)
    assert not cached.exists()
    assert other.fetch(cached) is True
    assert cached.read_bytes() == data
    assert _no_temp_files(other.layout.data_dir)


def test_a_cached_file_is_not_downloaded_again(tmp_path, s3_bucket):
    store = _store(tmp_path, "a", s3_bucket)
    mesh = store.layout.mesh_path(uuid.uuid4().hex, "ply")
    mesh.parent.mkdir(parents=True)
    mesh.write_bytes(b"local")
    assert store.fetch(mesh) is True  # the key does not exist: the cache answered without asking the store
    assert mesh.read_bytes() == b"local"


def test_a_missing_key_is_an_answer_not_an_error(tmp_path, s3_bucket):
    store = _store(tmp_path, "a", s3_bucket)
    preview = store.layout.view_preview_png(uuid.uuid4().hex, 3)
    assert store.fetch(preview) is False
    assert not preview.exists() and _no_temp_files(store.layout.data_dir)


def test_the_folder_of_previews_and_the_whole_object_are_published_and_removed(tmp_path, s3_bucket):
    store = _store(tmp_path, "a", s3_bucket)
    kept, removed = uuid.uuid4().hex, uuid.uuid4().hex
    for object_id in (kept, removed):
        templates = store.layout.templates_dir(object_id)
        templates.mkdir(parents=True)
        for view in range(3):
            store.layout.view_preview_png(object_id, view).write_bytes(b"png %d" % view)
        store.publish_folder(templates)
        mesh = store.layout.mesh_path(object_id, "obj")
        mesh.write_bytes(b"v 0 0 0")
        store.publish(mesh)
    assert len(_keys(s3_bucket)) == 8
    assert f"posebank/objects/{removed}/templates/view_00002.png" in _keys(s3_bucket)

    store.remove_object(removed)
    assert _keys(s3_bucket) == sorted([f"posebank/objects/{kept}/mesh.obj"] +
                                      [f"posebank/objects/{kept}/templates/view_0000{v}.png" for v in range(3)])
    store.remove_object(removed)  # nothing left: not an error


def test_keys_without_a_prefix_and_only_for_object_files(tmp_path, s3_bucket):
    store = S3Store(DataLayout(tmp_path), f"s3://{s3_bucket['bucket']}", endpoint_url=s3_bucket["endpoint"])
    object_id = uuid.uuid4().hex
    assert store.key(store.layout.bank_path(object_id)) == f"objects/{object_id}/bank.npz"
    with pytest.raises(ValueError):
        store.key(store.layout.db_path)  # not an object's file: never sent to the store


def test_an_unreachable_store_is_a_503_error_and_leaves_no_partial_file(tmp_path, s3_bucket):
    dead = S3Store(DataLayout(tmp_path / "a"), s3_bucket["url"], endpoint_url=f"http://127.0.0.1:{free_port()}")
    object_id = uuid.uuid4().hex
    bank = dead.layout.bank_path(object_id)
    bank.parent.mkdir(parents=True)
    bank.write_bytes(b"bank")
    missing = dead.layout.mesh_path(object_id, "ply")
    for call in (dead.check, lambda: dead.publish(bank), lambda: dead.fetch(missing),
                 lambda: dead.remove_object(object_id)):
        with pytest.raises(BankStoreUnavailable) as caught:
            call()
        assert caught.value.http_status == 503 and caught.value.code == "bank_store_unavailable"
        assert s3_bucket["url"] in caught.value.message
    assert not missing.exists() and _no_temp_files(dead.layout.data_dir)


def test_a_missing_bucket_fails_the_start_up_check(tmp_path, s3_bucket):
    store = S3Store(DataLayout(tmp_path), "s3://no-such-bucket-here/x", endpoint_url=s3_bucket["endpoint"])
    with pytest.raises(BankStoreUnavailable, match="no-such-bucket-here"):
        store.check()


def test_a_download_cut_short_leaves_nothing_in_the_cache(tmp_path):
    class HalfDownload:
        """A client whose transfer fails after writing half the file (a connection lost mid-body)."""

        def download_fileobj(self, bucket, key, handle):
            handle.write(b"half of a bank")
            raise EndpointConnectionError(endpoint_url="http://store")

    store = S3Store(DataLayout(tmp_path), "s3://bucket/p", client=HalfDownload())
    bank = store.layout.bank_path(uuid.uuid4().hex)
    with pytest.raises(BankStoreUnavailable):
        store.fetch(bank)
    assert not bank.exists() and _no_temp_files(tmp_path)


def test_access_denied_is_a_503_not_a_missing_key(tmp_path):
    class Refusing:
        def download_fileobj(self, bucket, key, handle):
            raise ClientError({"Error": {"Code": "AccessDenied", "Message": "no"}}, "GetObject")

    store = S3Store(DataLayout(tmp_path), "s3://bucket/p", client=Refusing())
    with pytest.raises(BankStoreUnavailable, match="AccessDenied"):
        store.fetch(store.layout.bank_path(uuid.uuid4().hex))


@pytest.mark.parametrize("url, expected", [("s3://banks", ("banks", "")), ("s3://banks/", ("banks", "")),
                                           ("s3://my.banks-1/a/b/", ("my.banks-1", "a/b"))])
def test_store_urls_parse(url, expected):
    assert parse_store_url(url) == expected


@pytest.mark.parametrize("url", ["banks", "gs://banks/x", "s3://", "s3://Banks/x", "s3://a/x", "file:///tmp"])
def test_bad_store_urls_are_refused(url):
    with pytest.raises(ValueError):
        parse_store_url(url)


def test_settings_refuse_the_combinations_that_make_no_sense(tmp_path):
    replicas = dict(data_dir=tmp_path, database_url="postgresql://db/posebank")
    settings = Settings(**replicas, bank_store_url="s3://banks/prod", s3_endpoint_url="http://minio:9000")
    assert settings.bank_store_url == "s3://banks/prod"
    with pytest.raises(ValidationError, match="needs POSEBANK_DATABASE_URL"):
        Settings(data_dir=tmp_path, bank_store_url="s3://banks/prod")
    with pytest.raises(ValidationError, match="POSEBANK_BANK_STORE_URL is not"):
        Settings(**replicas, s3_endpoint_url="http://minio:9000")
    with pytest.raises(ValidationError, match="s3://bucket/prefix"):
        Settings(**replicas, bank_store_url="/shared/banks")
    with pytest.raises(ValidationError, match="http"):
        Settings(**replicas, bank_store_url="s3://banks/prod", s3_endpoint_url="minio:9000")
    # empty, as a manifest lists an optional setting: unset, the folder store, and valid without a database
    unset = Settings(data_dir=tmp_path, bank_store_url="", s3_endpoint_url=" ")
    assert unset.bank_store_url is None and unset.s3_endpoint_url is None
    assert isinstance(open_store(unset, DataLayout(tmp_path)), FolderStore)
    assert isinstance(open_store(settings, DataLayout(tmp_path)), S3Store)


def test_serve_refuses_a_bank_store_without_a_database(monkeypatch, tmp_path, capsys):
    from service.cli import main

    monkeypatch.setenv("POSEBANK_BANK_STORE_URL", "s3://banks/prod")
    monkeypatch.delenv("POSEBANK_DATABASE_URL", raising=False)
    assert main(["serve", "--data-dir", str(tmp_path)]) == 2
    assert "POSEBANK_BANK_STORE_URL (an S3 bank store) is for replicas" in capsys.readouterr().err


# ---------------------------------------------------------------------- one replica with the S3 store, in process
def _replica(app_factory, tmp_path: Path, postgres_url: str, s3_bucket: dict, **overrides):
    return app_factory(data_dir=tmp_path / "cache", database_url=postgres_url, bank_store_url=s3_bucket["url"],
                       s3_endpoint_url=s3_bucket["endpoint"], **overrides)


def _served(client, object_id: str) -> bool:
    response = client.post("/pose", files={"image": ("q.png", png_bytes(sample_image()))},
                           data={"object_ids": object_id})
    assert response.status_code in (200, 409), response.text
    return response.status_code == 200


def _until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.1)


@pytest.mark.slow
def test_a_bank_whose_upload_fails_is_never_ready_and_is_built_again(app_factory, tmp_path, postgres_url,
                                                                      s3_bucket):
    """The bank's upload fails once: the object is not marked ready (nor served) without its bank in the store;
    the job is not failed either (a store outage is not the mesh's fault) but claimed again after its lease."""
    client = _replica(app_factory, tmp_path, postgres_url, s3_bucket, build_lease_s=1.0)
    store = client.app.state.runtime.bank_store
    publish, failures = store.publish, []

    def publish_failing_the_first_bank(path: Path) -> None:
        if path.name == "bank.npz" and not failures:
            failures.append(path)
            raise BankStoreUnavailable("the bank store is unavailable (test)")
        publish(path)

    store.publish = publish_failing_the_first_bank
    object_id = register(client, box_ply(), "box")["id"]
    bank_key = f"posebank/objects/{object_id}/bank.npz"
    assert f"posebank/objects/{object_id}/mesh.ply" in _keys(s3_bucket)  # published when registered

    def not_ready_without_its_bank() -> bool:
        info = client.get(f"/objects/{object_id}", headers=AUTH).json()
        if info["status"] == "ready":
            return True
        assert info["status"] in ("queued", "rendering", "embedding"), info
        if _served(client, object_id):
            # The build may have committed between the two requests; a replica serves only what is committed
            # ready, so once served the object must read ready.
            info = client.get(f"/objects/{object_id}", headers=AUTH).json()
            assert info["status"] == "ready", f"served before it is ready: {info}"
            return True
        return False

    _until(not_ready_without_its_bank, 120, "the box built after its bank's upload failed once")
    assert failures, "the failing upload never ran"
    assert bank_key in _keys(s3_bucket)
    with psycopg.connect(postgres_url, autocommit=True) as db:
        assert db.execute("SELECT attempts FROM jobs WHERE object_id = %s", (object_id,)).fetchone() == (2,)
    stored = s3_bucket["client"].get_object(Bucket=s3_bucket["bucket"], Key=bank_key)["Body"].read()
    assert stored == (tmp_path / "cache" / "objects" / object_id / "bank.npz").read_bytes()
    previews = [key for key in _keys(s3_bucket) if "/templates/" in key]
    assert len(previews) == 16  # upper-0: one preview per view
    _until(lambda: _served(client, object_id), 30, "the replica serves the box it built")


@pytest.mark.slow
def test_a_bank_store_outage_is_a_503_and_pose_goes_on(app_factory, tmp_path, postgres_url, s3_bucket):
    client = _replica(app_factory, tmp_path, postgres_url, s3_bucket)
    object_id = register(client, box_ply(), "box")["id"]
    assert wait_status(client, object_id)["status"] == "ready"
    _until(lambda: _served(client, object_id), 30, "the replica serves the box")
    cached = tmp_path / "cache" / "objects" / object_id
    shutil.rmtree(cached / "templates")
    (cached / "mesh.ply").unlink()
    # from here on the store does not answer
    store = client.app.state.runtime.bank_store
    store.client = boto3.client("s3", endpoint_url=f"http://127.0.0.1:{free_port()}")

    for path in (f"/objects/{object_id}/templates/0.png", f"/objects/{object_id}/coarse-mesh"):
        response = client.get(path, headers=AUTH)
        assert_error(response, 503, "bank_store_unavailable")
        assert response.headers["Retry-After"] == "1"
    assert _served(client, object_id)  # from the bank in the cache
    # a registration cannot publish its mesh: refused, nothing kept (no row, no file)
    response = client.post("/objects", headers=AUTH, data={"name": "second box"},
                           files={"mesh": ("m.ply", box_ply((30.0, 30.0, 30.0)))})
    assert_error(response, 503, "bank_store_unavailable")
    assert [o["id"] for o in client.get("/objects", headers=AUTH).json()["objects"]] == [object_id]
    assert sorted(p.name for p in (tmp_path / "cache" / "objects").iterdir()) == [object_id]
    # the delete goes through (the object is gone); its keys stay in the store, logged to be removed by hand
    assert client.delete(f"/objects/{object_id}", headers=AUTH).status_code == 204
    assert not cached.exists()
    assert f"posebank/objects/{object_id}/bank.npz" in _keys(s3_bucket)


def test_one_box_never_imports_boto3():
    """boto3 is imported by the S3 store only: the service, its settings and the folder store run without it."""
    import subprocess
    import sys

    from service.config import REPO_ROOT

    code = ("import sys, tempfile; from service.app import create_app; from service.config import Settings; "
            "from service.store.blobs import open_store; from service.store.files import DataLayout; "
            "d = tempfile.mkdtemp(); open_store(Settings(data_dir=d), DataLayout(d)).fetch(DataLayout(d).db_path); "
            "create_app(Settings(data_dir=d)); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('boto3', 'botocore', 'torch')))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
