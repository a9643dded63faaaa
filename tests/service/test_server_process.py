"""A real ``posebank serve`` process on 127.0.0.1: register two LM-O meshes, pose a real crop, restart."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from service_helpers import ADMIN_TOKEN, AUTH, LMO_DIR, free_port, start_server, stop_server

from service.config import REPO_ROOT

pytestmark = pytest.mark.slow

SCENE = LMO_DIR / "test" / "000002"
IMAGE_ID = "3"   # the can (obj 5) is 96 % visible here and stands clear of the driller
CAN, DRILLER = 5, 8
VIEWS = {"views": "upper-1", "inplane_step_deg": "360"}  # 71 templates each: ~10 s per object to build


def _pose(client: httpx.Client) -> dict:
    info = json.loads((SCENE / "scene_gt_info.json").read_text())[IMAGE_ID]
    gt = json.loads((SCENE / "scene_gt.json").read_text())[IMAGE_ID]
    index = next(i for i, g in enumerate(gt) if g["obj_id"] == CAN)
    assert info[index]["visib_fract"] > 0.8
    K = json.loads((SCENE / "scene_camera.json").read_text())[IMAGE_ID]["cam_K"]
    image = (SCENE / "rgb" / f"{int(IMAGE_ID):06d}.png").read_bytes()
    response = client.post("/pose", files={"image": ("scene.png", image, "image/png")},
                           data={"bbox": ",".join(map(str, info[index]["bbox_obj"])), "K": json.dumps(K),
                                 "top_k": "2"})
    assert response.status_code == 200, response.text
    body = response.json()
    body["gt_R"] = np.array(gt[index]["cam_R_m2c"]).reshape(3, 3)
    body["bbox_text"], body["K_text"] = ",".join(map(str, info[index]["bbox_obj"])), ",".join(map(str, K))
    return body


def _cli(*args: str) -> dict:
    """Run a ``posebank`` client subcommand; it prints the JSON answer on stdout."""
    result = subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout)


def test_real_server_register_pose_restart(tmp_path):
    assert SCENE.is_dir(), f"LM-O test data missing at {SCENE}"
    data_dir, port, log_path = tmp_path / "data", free_port(), tmp_path / "server.log"
    base = f"http://127.0.0.1:{port}"
    process = start_server(data_dir, port, log_path)
    try:
        with httpx.Client(base_url=base, timeout=60) as client:
            names = {}
            can_mesh = LMO_DIR / "models" / f"obj_{CAN:06d}.ply"
            with can_mesh.open("rb") as handle:
                response = client.post("/objects", headers=AUTH, data={"name": "can", **VIEWS},
                                       files={"mesh": (can_mesh.name, handle)})
            assert response.status_code == 202, response.text
            names[response.json()["id"]] = "can"
            # the driller through the client command, waiting until it is built
            registered = _cli("register", str(LMO_DIR / "models" / f"obj_{DRILLER:06d}.ply"), "--name", "driller",
                              "--views", VIEWS["views"], "--inplane-step-deg", VIEWS["inplane_step_deg"],
                              "--token", ADMIN_TOKEN, "--wait", "--url", base)
            assert registered["status"] == "ready", registered
            names[registered["id"]] = "driller"
            deadline = time.monotonic() + 90
            while True:
                objects = client.get("/objects", headers=AUTH).json()["objects"]
                if all(o["status"] in ("ready", "failed") for o in objects) or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert [o["status"] for o in objects] == ["ready", "ready"], objects
            first = _pose(client)
            from_cli = _cli("pose", str(SCENE / "rgb" / f"{int(IMAGE_ID):06d}.png"), "--bbox", first["bbox_text"],
                            "--K", first["K_text"], "--url", base)
            assert from_cli["object_id"] == first["object_id"]
            assert from_cli["template_index"] == first["template_index"]
    finally:
        stop_server(process, log_path)

    R = np.array(first["rotation"]["matrix"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.isclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert first["object_name"] == "can" and names[first["object_id"]] == "can"
    assert first["rotation"]["frame"] == "camera" and len(first["translation_mm"]) == 3
    error_deg = np.degrees(np.arccos(np.clip((np.trace(R.T @ first["gt_R"]) - 1) / 2, -1, 1)))
    assert error_deg < 30, f"rotation {error_deg:.1f}° from ground truth"

    process = start_server(data_dir, free_port(), log_path)  # restart on the same data dir (new port)
    try:
        port = process.args[process.args.index("--port") + 1]
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            assert client.get("/readyz").json()["objects_loaded"] == 2
            again = _pose(client)
    finally:
        stop_server(process, log_path)
    assert again["object_id"] == first["object_id"] and again["template_index"] == first["template_index"]
    assert np.allclose(again["rotation"]["matrix"], first["rotation"]["matrix"])
    assert np.allclose(again["translation_mm"], first["translation_mm"])
