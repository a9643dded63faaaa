"""Helpers for the REST service tests (imported by name; conftest.py holds the fixtures)."""

from __future__ import annotations

import io
import os
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import trimesh
from fastapi.testclient import TestClient
from PIL import Image

from service.config import REPO_ROOT, Settings

ADMIN_TOKEN = "test-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
# 16 views, no in-plane copies: the smallest template set the viewpoints module makes (seconds to build).
SMALL_VIEWS = {"views": "upper-0", "inplane_step_deg": "360"}
LMO_DIR = REPO_ROOT.parent / "shared" / "data" / "lmo_bop"


def make_settings(data_dir: Path, **overrides) -> Settings:
    # min_confidence 0: these tests check the answers the matcher gives for toy images (a grey box, 16 templates),
    # which the calibrated default would often call no match; rejection has its own tests (test_pose_confidence).
    values = dict(data_dir=data_dir, admin_token=ADMIN_TOKEN, views="upper-0", inplane_step_deg=360.0,
                  ort_intra_threads=2, min_confidence=0.0)
    values.update(overrides)
    return Settings(**values)


def box_ply(extents=(60.0, 40.0, 20.0)) -> bytes:
    return trimesh.creation.box(extents=extents).export(file_type="ply")


def cylinder_ply() -> bytes:
    return trimesh.creation.cylinder(radius=25.0, height=70.0, sections=24).export(file_type="ply")


def png_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def sample_image(height: int = 96, width: int = 128) -> np.ndarray:
    """A grey rectangle on black: object-like enough for a score, cheap to make."""
    image = np.zeros((height, width, 3), np.uint8)
    image[height // 4: 3 * height // 4, width // 4: 3 * width // 4] = (170, 170, 170)
    return image


def wait_status(client: TestClient, object_id: str, statuses=("ready", "failed", "stale"),
                timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(f"/objects/{object_id}", headers=AUTH).json()
        if body["status"] in statuses or time.monotonic() > deadline:
            return body
        time.sleep(0.05)


def register(client: TestClient, mesh: bytes, name: str, filename: str = "mesh.ply", **fields) -> dict:
    response = client.post("/objects", headers=AUTH, data={"name": name, **SMALL_VIEWS, **fields},
                           files={"mesh": (filename, mesh)})
    assert response.status_code == 202, response.text
    return response.json()




def assert_error(response, status: int, code: str | None = None) -> dict:
    """The response has ``status`` and the one error shape (and ``code``, when given); returns the error."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_header_only(width: int, height: int) -> bytes:
    """A PNG claiming width×height with only a few bytes of pixel data: header readable, undecodable."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 16))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(data_dir: Path, port: int, log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """A real ``posebank serve`` on 127.0.0.1:``port`` over ``data_dir`` with the tests' admin token (and ``env``
    on top), its output appended to ``log_path``; returns once /readyz answers 200."""
    env = {**os.environ, "POSEBANK_DATA_DIR": str(data_dir), "POSEBANK_ADMIN_TOKEN": ADMIN_TOKEN, **(env or {})}
    log = log_path.open("ab")
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1",
                                "--port", str(port)], cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert process.poll() is None, log_path.read_text()[-3000:]
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    process.kill()
    raise AssertionError("server did not become ready:\n" + log_path.read_text()[-3000:])


def stop_server(process: subprocess.Popen, log_path: Path) -> None:
    """Graceful stop. uvicorn re-raises the caught SIGTERM after its shutdown, hence -SIGTERM, not 0."""
    process.send_signal(signal.SIGTERM)
    try:
        assert process.wait(30) in (0, -signal.SIGTERM)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    assert "Application shutdown complete" in log_path.read_text()
