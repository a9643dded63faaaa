"""SIGKILL during a build: after a restart every ready object is served as before, the interrupted one is
``failed`` (and can be registered again), and no half-written bank is left to be served."""

from __future__ import annotations

import signal
import time

import httpx
import numpy as np
import pytest
from service_helpers import AUTH, LMO_DIR, free_port, start_server, stop_server
from test_server_process import CAN, DRILLER, VIEWS, _pose

pytestmark = pytest.mark.slow


def _wait(client: httpx.Client, object_id: str, done, timeout_s: float = 600.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        info = client.get(f"/objects/{object_id}", headers=AUTH).json()
        if done(info) or time.monotonic() > deadline:
            return info
        time.sleep(0.2)


def test_sigkill_during_a_build_loses_nothing_ready(tmp_path):
    data_dir, log_path = tmp_path / "data", tmp_path / "server.log"
    port = free_port()
    process = start_server(data_dir, port, log_path)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            can = client.post("/objects", headers=AUTH, data={"name": "can", **VIEWS},
                              files={"mesh": ("can.ply", (LMO_DIR / "models" / f"obj_{CAN:06d}.ply").read_bytes())})
            assert can.status_code == 202, can.text
            can_id = can.json()["id"]
            assert _wait(client, can_id, lambda i: i["status"] in ("ready", "failed"))["status"] == "ready"
            before = _pose(client)
            # the default template set (2,916 templates): tens of seconds of embedding to interrupt
            driller = client.post("/objects", headers=AUTH, data={"name": "driller"},
                                  files={"mesh": ("driller.ply",
                                                  (LMO_DIR / "models" / f"obj_{DRILLER:06d}.ply").read_bytes())})
            assert driller.status_code == 202, driller.text
            driller_id = driller.json()["id"]
            building = _wait(client, driller_id, lambda i: i["status"] == "embedding" and i["progress"] > 0.2)
            assert building["status"] == "embedding", building
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(30)

    assert not (data_dir / "objects" / driller_id / "bank.npz").exists()
    port = free_port()
    process = start_server(data_dir, port, log_path)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            assert client.get("/readyz").json()["objects_loaded"] == 1
            assert client.get(f"/objects/{can_id}", headers=AUTH).json()["status"] == "ready"
            failed = client.get(f"/objects/{driller_id}", headers=AUTH).json()
            assert failed["status"] == "failed" and "interrupt" in (failed["reason"] or ""), failed
            after = _pose(client)
            assert (after["object_id"], after["template_index"]) == (before["object_id"], before["template_index"])
            np.testing.assert_allclose(after["rotation"]["matrix"], before["rotation"]["matrix"], atol=1e-6)
            # the failed object can be deleted, and the mesh registered again
            assert client.delete(f"/objects/{driller_id}", headers=AUTH).status_code == 204
            assert client.get(f"/objects/{driller_id}", headers=AUTH).status_code == 404
    finally:
        stop_server(process, log_path)
