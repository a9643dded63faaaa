"""Two ``posebank serve`` replicas on loopback over one PostgreSQL database and one bank folder: an object
registered on one is served by the other within seconds, one deleted on the other stops being served, and
when the replica building an object is SIGKILLed its lease expires and the other builds it, with no bank
ever served before it is complete. The same register/serve/delete round also runs with no shared folder:
each replica its own data dir, every object file through the S3 bank store (moto's server on loopback)."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import psycopg
import pytest
from service_helpers import AUTH, box_ply, cylinder_ply, free_port, png_bytes, sample_image, start_server, stop_server

from service.engine.match.bank import load_bank

pytestmark = pytest.mark.slow

LEASE_S = 2.0
# Long enough that every change below has to arrive by notice, not by the periodic resync.
REPLICA_ENV = {"POSEBANK_BUILD_LEASE_S": str(LEASE_S), "POSEBANK_SYNC_INTERVAL_S": "600"}
# A notice arrives at once; the replica then loads and prepares the bank, which in a process's first bank
# includes compiling the matching stages (seconds on a 2-core machine).
NOTICE_WAIT_S = 15.0
QUERY = {"image": ("q.png", png_bytes(sample_image()))}
# 71 templates: a build of some seconds, long enough to be caught and killed in its embedding stage.
SLOW_VIEWS = {"views": "upper-1", "inplane_step_deg": "360"}
SMALL_VIEWS = {"views": "upper-0", "inplane_step_deg": "360"}


def _serves(client: httpx.Client, object_id: str) -> bool:
    # min_confidence 0: whether the object is served, not whether the toy query convinces the calibration
    response = client.post("/pose", files=QUERY, data={"object_ids": object_id, "min_confidence": "0"})
    if response.status_code == 200:
        assert response.json()["object_id"] == object_id
        return True
    assert response.status_code in (404, 409), response.text
    return False


def _until(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(0.1)


def _register(client: httpx.Client, mesh: bytes, name: str, views: dict) -> str:
    response = client.post("/objects", headers=AUTH, data={"name": name, **views}, files={"mesh": ("m.ply", mesh)})
    assert response.status_code == 202, response.text
    return response.json()["id"]


def _status(client: httpx.Client, object_id: str) -> dict:
    return client.get(f"/objects/{object_id}", headers=AUTH).json()


@dataclass
class Replicas:
    processes: dict[str, subprocess.Popen]
    clients: dict[str, httpx.Client]
    logs: dict[str, Path]


@contextmanager
def _replicas(data_dirs: dict[str, Path], tmp_path: Path, env: dict[str, str]) -> Iterator[Replicas]:
    """One ``posebank serve`` per entry of ``data_dirs`` (name → its data dir), started at once, with ``env``;
    the ones still running are stopped (gracefully) at the end."""
    logs = {name: tmp_path / f"{name}.log" for name in data_dirs}
    ports = {name: free_port() for name in data_dirs}
    processes: dict[str, subprocess.Popen] = {}
    clients: dict[str, httpx.Client] = {}
    try:
        with ThreadPoolExecutor(len(data_dirs)) as pool:
            starting = {name: pool.submit(start_server, data_dirs[name], ports[name], logs[name], env)
                        for name in data_dirs}
            for name, future in starting.items():
                if future.exception() is None:
                    processes[name] = future.result()
            for future in starting.values():
                future.result()  # raises a failed start's error once the others are in ``processes``
        clients = {name: httpx.Client(base_url=f"http://127.0.0.1:{ports[name]}", timeout=60) for name in data_dirs}
        yield Replicas(processes, clients, logs)
    finally:
        for client in clients.values():
            client.close()
        for name, process in processes.items():
            if process.poll() is None:
                stop_server(process, logs[name])


def test_two_replicas_share_objects_builds_and_a_crash(tmp_path: Path, postgres_url: str):
    data_dir = tmp_path / "banks"  # the shared bank folder
    env = {**REPLICA_ENV, "POSEBANK_DATABASE_URL": postgres_url}
    with _replicas({"a": data_dir, "b": data_dir}, tmp_path, env) as replicas:
        processes, clients, logs = replicas.processes, replicas.clients, replicas.logs
        a, b = clients["a"], clients["b"]

        # register on A → B serves it, by notice
        box = _register(a, box_ply(), "box", SMALL_VIEWS)
        _until(lambda: _status(a, box)["status"] == "ready", 60, "the box built")
        _until(lambda: _serves(b, box), NOTICE_WAIT_S, "B serves the box registered on A")
        _until(lambda: _serves(a, box), NOTICE_WAIT_S, "A serves it too")  # by notice, or after its own commit
        assert _status(b, box)["status"] == "ready"

        # delete on B → A stops serving it
        assert b.delete(f"/objects/{box}", headers=AUTH).status_code == 204
        _until(lambda: not _serves(a, box), NOTICE_WAIT_S, "A stops serving the box deleted on B")
        assert a.get(f"/objects/{box}", headers=AUTH).status_code == 404
        assert not (data_dir / "objects" / box).exists()

        # SIGKILL the replica that builds an object → its lease expires and the other one builds it
        slow = _register(a, cylinder_ply(), "cylinder", SLOW_VIEWS)
        with psycopg.connect(postgres_url, autocommit=True) as db:
            def lease():
                row = db.execute("SELECT lease_owner, attempts FROM jobs WHERE object_id = %s", (slow,)).fetchone()
                return row if row and row[0] else None

            _until(lambda: _status(a, slow)["status"] == "embedding", 60, "the cylinder's build reaches its embedding")
            owner, attempts = lease()
            assert attempts == 1
            builder = next(name for name, p in processes.items() if f":{p.pid}:" in owner)
            survivor = "b" if builder == "a" else "a"
            processes[builder].send_signal(signal.SIGKILL)
            processes[builder].wait(30)
            killed_at = time.monotonic()
            bank = data_dir / "objects" / slow / "bank.npz"
            assert not bank.exists(), "the killed build left a bank"
            alive = clients[survivor]

            # not ready and not served until the survivor has built all of it
            def built():
                info = _status(alive, slow)
                if info["status"] != "ready":
                    assert info["status"] in ("queued", "rendering", "embedding"), info
                    assert not _serves(alive, slow), "a bank served before its object is ready"
                return info if info["status"] == "ready" else None

            info = _until(built, 60, "the survivor finishes the killed replica's build")
            assert time.monotonic() - killed_at > LEASE_S * 0.5  # taken over after the lease, not before
            owner, attempts = lease()
            assert attempts == 2 and f":{processes[survivor].pid}:" in owner, (owner, attempts)
            assert info["template_count"] == 71 and info["reason"] is None, info
            assert len(load_bank(bank)) == 71
            assert not [p.name for p in bank.parent.iterdir() if p.name.endswith(".tmp")]
            _until(lambda: _serves(alive, slow), NOTICE_WAIT_S, "the survivor serves the object it built")
        assert "lease expired" in logs[survivor].read_text()


def test_two_replicas_with_their_own_folders_share_objects_through_the_s3_store(tmp_path: Path, postgres_url: str,
                                                                                 s3_bucket: dict):
    """No shared folder: each replica has its own data dir (its cache), and every object file goes through the
    S3 bank store (moto's server). Registered on A → B serves it and returns its template images and coarse mesh
    (fetched from the store); deleted on B → A stops serving it, and its keys and cached files are gone."""
    env = {**REPLICA_ENV, "POSEBANK_DATABASE_URL": postgres_url, "POSEBANK_BANK_STORE_URL": s3_bucket["url"],
           "POSEBANK_S3_ENDPOINT_URL": s3_bucket["endpoint"]}
    data_dirs = {name: tmp_path / f"cache-{name}" for name in ("a", "b")}

    def keys() -> list[str]:
        answer = s3_bucket["client"].list_objects_v2(Bucket=s3_bucket["bucket"])
        return sorted(item["Key"] for item in answer.get("Contents", []))

    with _replicas(data_dirs, tmp_path, env) as replicas:
        processes, clients = replicas.processes, replicas.clients
        a, b = clients["a"], clients["b"]

        box = _register(a, box_ply(), "box", SMALL_VIEWS)
        info = _until(lambda: (lambda i: i if i["status"] == "ready" else None)(_status(a, box)), 60, "the box built")
        prefix = f"posebank/objects/{box}/"
        # ready means whole in the store: the mesh, one preview per view, and the bank
        assert {f"{prefix}mesh.ply", f"{prefix}bank.npz"} <= set(keys())
        assert len([k for k in keys() if k.startswith(f"{prefix}templates/")]) == info["template_count"] == 16
        with psycopg.connect(postgres_url, autocommit=True) as db:
            (owner,) = db.execute("SELECT lease_owner FROM jobs WHERE object_id = %s", (box,)).fetchone()
        builder = next(name for name, process in processes.items() if f":{process.pid}:" in owner)
        other, other_dir = clients["b" if builder == "a" else "a"], data_dirs["b" if builder == "a" else "a"]

        _until(lambda: _serves(b, box), NOTICE_WAIT_S, "B serves the box registered on A")
        _until(lambda: _serves(a, box), NOTICE_WAIT_S, "A serves it too")
        # the replica that did not build it downloaded the bank, and fetches previews and the mesh on demand
        assert (other_dir / "objects" / box / "bank.npz").is_file()
        assert not (other_dir / "objects" / box / "templates").exists()
        for client in (a, b):
            png = client.get(f"/objects/{box}/templates/3.png", headers=AUTH)
            assert png.status_code == 200 and png.content.startswith(b"\x89PNG"), png.text
            assert client.get(f"/objects/{box}/coarse-mesh", headers=AUTH).status_code == 200
        stored = s3_bucket["client"].get_object(Bucket=s3_bucket["bucket"], Key=f"{prefix}templates/view_00003.png")
        assert (other_dir / "objects" / box / "templates" / "view_00003.png").read_bytes() == stored["Body"].read()
        assert other.get(f"/objects/{box}", headers=AUTH).json()["status"] == "ready"

        # delete on B → A stops serving it; the store and both caches lose its files
        assert b.delete(f"/objects/{box}", headers=AUTH).status_code == 204
        _until(lambda: not _serves(a, box), NOTICE_WAIT_S, "A stops serving the box deleted on B")
        assert a.get(f"/objects/{box}", headers=AUTH).status_code == 404
        assert not [k for k in keys() if k.startswith(prefix)]
        _until(lambda: not any((d / "objects" / box).exists() for d in data_dirs.values()), NOTICE_WAIT_S,
               "both replicas drop the deleted box from their caches")
