"""Peak memory one POST /pose can make the server use, for images of extreme shapes, boxes and sizes.

Starts ``posebank serve`` on 127.0.0.1 (data dir under runs/, one LM-O object with a small template set,
built once), warms it up, then for each case resets the server's peak-RSS counter (``/proc/PID/clear_refs``,
Linux), sends the request and prints the peak RSS above the RSS before it (``VmHWM − VmRSS``): what that
request needed on top of a served engine. Cases run one at a time, each several times (the largest is kept).

    .venv/bin/python benchmarks/bench_request_memory.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load_test import LMO, REPO_ROOT, TOKEN, free_port, proc_status_kb, query_request, start_server  # noqa: E402


def png(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def noise(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def cases() -> list[tuple[str, dict, dict]]:
    """(name, files, form data) for each request measured."""
    frame_files, frame_data = query_request()
    big = 6_000  # 36 MP: under the 40 MP default limit, as large a frame as the server accepts
    big_png = png(np.zeros((big, big, 3), np.uint8))
    mask = np.zeros((big, big), np.uint8)
    mask[2_000:4_000, 2_000:4_000] = 255
    return [
        ("LM-O 640x480 frame + box + K", frame_files, frame_data),
        ("224x224 crop, no box", {"image": ("c.png", png(noise(224, 224)))}, {}),
        ("100000x1 image, no box", {"image": ("w.png", png(noise(1, 100_000)))}, {}),
        ("1x100000 image, no box", {"image": ("t.png", png(noise(100_000, 1)))}, {}),
        ("2x20000 image, no box", {"image": ("t.png", png(noise(20_000, 2)))}, {}),
        ("640x480, 1x1 box", {"image": ("f.png", png(noise(480, 640)))}, {"bbox": "320,240,1,1"}),
        ("640x480, box 4x the image, mostly outside", {"image": ("f.png", png(noise(480, 640)))},
         {"bbox": "-2000,-1500,2560,1920"}),
        (f"{big}x{big} image, no box", {"image": ("b.png", big_png)}, {}),
        (f"{big}x{big} image + {big}x{big} mask", {"image": ("b.png", big_png), "mask": ("m.png", png(mask))}, {}),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, default=REPO_ROOT / "runs" / "request_memory_data")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    args.data_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    server = start_server(args.data_dir, port, args.data_dir / "server.log")
    headers = {"Authorization": f"Bearer {TOKEN}"}
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=300) as client:
            if not [o for o in client.get("/objects", headers=headers).json()["objects"] if o["status"] == "ready"]:
                mesh = (LMO / "models" / "obj_000005.ply").read_bytes()
                client.post("/objects", headers=headers, files={"mesh": ("can.ply", mesh)},
                            data={"name": "can", "views": "upper-1", "inplane_step_deg": "90"}).raise_for_status()
                while client.get("/objects", headers=headers).json()["objects"][0]["status"] != "ready":
                    time.sleep(1)
            measured = cases()
            for _, files, data in measured[:2]:  # warm-up: arenas, ORT buffers, numba
                for _ in range(3):
                    client.post("/pose", files=files, data=data).raise_for_status()
            print(f"server RSS after warm-up: {proc_status_kb(server.pid, 'VmRSS') / 1024:.0f} MB")
            print(f"{'request':48s} {'status':>6s} {'peak above RSS before (MB)':>27s}")
            for name, files, data in measured:
                peaks, status = [], None
                for _ in range(args.repeats):
                    Path(f"/proc/{server.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
                    before = proc_status_kb(server.pid, "VmRSS")
                    status = client.post("/pose", files=files, data=data).status_code
                    peaks.append(proc_status_kb(server.pid, "VmHWM") - before)
                print(f"{name:48s} {status:>6d} {max(peaks) / 1024:>27.1f}", flush=True)
    finally:
        server.terminate()
        server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
