"""Load test of POST /pose on loopback: latency percentiles and throughput at concurrency 1, 4, 16, then an
overload burst that must be shed (503 + Retry-After), and the server's RSS before/after.

By default it starts ``posebank serve`` itself on 127.0.0.1 with a data dir under runs/ and makes sure
10 objects × 301 templates (``upper-2`` views, no in-plane copies: ``inplane_step_deg=360``) are
registered, building the missing ones first (minutes, once; the data dir is reused by later runs).

    .venv/bin/python benchmarks/load_test.py                      # start a server, build, measure
    .venv/bin/python benchmarks/load_test.py --url http://127.0.0.1:8000 --token T [--pid PID]

Two other measurements on the same server (instead of the concurrency phases):

    .venv/bin/python benchmarks/load_test.py --soak 10000      # RSS every 500 requests; growth after warm-up
    .venv/bin/python benchmarks/load_test.py --during-build    # p50/p99 idle, then while a mesh is registered

``--during-build`` registers the LM-O driller with the service's default template set (2,916 templates), sends
requests at concurrency 1 until it is ready, and deletes it again.

Every phase is bounded by a request count and a wall-clock limit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx

REPO_ROOT = Path(__file__).resolve().parent.parent
LMO = REPO_ROOT.parent / "shared" / "data" / "lmo_bop"
VIEWS, INPLANE_STEP = "upper-2", "360"
TOKEN = "load-test-token"


def primitive_meshes() -> dict[str, bytes]:
    import trimesh

    shapes = {
        "box": trimesh.creation.box(extents=(80, 50, 30)),
        "cylinder": trimesh.creation.cylinder(radius=30, height=90, sections=32),
        "cone": trimesh.creation.cone(radius=35, height=80, sections=32),
        "capsule": trimesh.creation.capsule(radius=20, height=70),
        "annulus": trimesh.creation.annulus(r_min=15, r_max=40, height=20, sections=32),
        "icosphere": trimesh.creation.icosphere(subdivisions=2, radius=40),
    }
    return {name: mesh.export(file_type="ply") for name, mesh in shapes.items()}


def objects_to_register() -> dict[str, tuple[str, bytes]]:
    meshes = {f"lmo-{i:02d}": (f"obj_{i:06d}.ply", (LMO / "models" / f"obj_{i:06d}.ply").read_bytes())
              for i in (1, 5, 6, 8)}
    meshes.update({name: (f"{name}.ply", data) for name, data in primitive_meshes().items()})
    return meshes


def proc_status_kb(pid: int, key: str) -> int | None:
    """A kB field of /proc/PID/status (VmRSS: resident now, VmHWM: peak resident), None if absent."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return None


def rss_mb(pid: int | None) -> float | None:
    kb = None if pid is None else proc_status_kb(pid, "VmRSS")
    return None if kb is None else kb / 1024


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(data_dir: Path, port: int, log_path: Path) -> subprocess.Popen:
    env = {**os.environ, "POSEBANK_DATA_DIR": str(data_dir), "POSEBANK_ADMIN_TOKEN": TOKEN,
           "POSEBANK_LOG_LEVEL": "WARNING"}
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port",
                                str(port)], cwd=REPO_ROOT, env=env, stdout=log_path.open("ab"),
                               stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"server exited; see {log_path}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    process.kill()
    raise SystemExit(f"server not ready after 120 s; see {log_path}")


def ensure_objects(client: httpx.Client, headers: dict, build_timeout_s: float) -> list[dict]:
    existing = {o["name"]: o for o in client.get("/objects", headers=headers).json()["objects"]
                if o["status"] in ("queued", "rendering", "embedding", "ready")}
    for name, (filename, data) in objects_to_register().items():
        if name in existing:
            continue
        while True:
            response = client.post("/objects", headers=headers, files={"mesh": (filename, data)},
                                   data={"name": name, "views": VIEWS, "inplane_step_deg": INPLANE_STEP})
            if response.status_code != 503:
                break
            time.sleep(float(response.headers.get("retry-after", "1")))
        response.raise_for_status()
        print(f"registered {name}: {response.json()['id']}", flush=True)
    deadline = time.monotonic() + build_timeout_s
    while True:
        objects = client.get("/objects", headers=headers).json()["objects"]
        pending = [o for o in objects if o["status"] in ("queued", "rendering", "embedding")]
        if not pending:
            return [o for o in objects if o["status"] == "ready"]
        if time.monotonic() > deadline:
            raise SystemExit(f"objects still building after {build_timeout_s} s: {[o['name'] for o in pending]}")
        print(f"building: {len(pending)} left, {pending[0]['name']} {pending[0]['status']} "
              f"{pending[0]['progress']:.0%}", flush=True)
        time.sleep(10)


QUERY_MODE: dict = {"mode": "full", "crop_box": False}


def query_request() -> tuple[dict, dict]:
    """The LM-O scene 2 image 3 with the can's box and the camera K: full image + bbox, as a robot sends;
    or (``--crop``) a 224×224 PNG crop around that box, sent alone (the crop is the query: the server detects in
    it, then answers the better of its detections and the whole crop), with ``--crop-box`` sent with the box
    0,0,224,224 (the whole crop as the box, no detection)."""
    scene = LMO / "test" / "000002"
    info = json.loads((scene / "scene_gt_info.json").read_text())["3"]
    gt = json.loads((scene / "scene_gt.json").read_text())["3"]
    bbox = info[next(i for i, g in enumerate(gt) if g["obj_id"] == 5)]["bbox_obj"]
    K = json.loads((scene / "scene_camera.json").read_text())["3"]["cam_K"]
    image_bytes = (scene / "rgb" / "000003.png").read_bytes()
    if QUERY_MODE["mode"] == "crop":
        import cv2
        import numpy as np

        from service.engine.geometry.crop import square_crop

        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        crop, _ = square_crop(rgb, np.array(bbox, float), 224, margin=1.0)
        ok, png = cv2.imencode(".png", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
        fields = {"bbox": "0,0,224,224"} if QUERY_MODE.get("crop_box") else {}
        return {"image": ("crop.png", png.tobytes(), "image/png")}, fields
    files = {"image": ("scene.png", image_bytes, "image/png")}
    return files, {"bbox": ",".join(map(str, bbox)), "K": json.dumps(K)}


async def run_phase(url: str, concurrency: int, requests: int, time_limit_s: float, headers: dict) -> dict:
    files, data = query_request()
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    retry_after: set[str] = set()
    stage_ms: dict[str, list[float]] = {}  # the server's own timing_ms, per stage
    issued = 0
    deadline = time.monotonic() + time_limit_s

    async def worker(client: httpx.AsyncClient) -> None:
        nonlocal issued
        while issued < requests and time.monotonic() < deadline:
            issued += 1
            started = time.perf_counter()
            try:
                response = await client.post("/pose", files=files, data=data, headers=headers)
            except httpx.TransportError as exc:  # counted, not fatal: a load test reports what clients saw
                key = f"transport error: {type(exc).__name__} after {time.perf_counter() - started:.2f} s"
                statuses[key] = statuses.get(key, 0) + 1
                continue
            elapsed = time.perf_counter() - started
            statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
            if response.status_code == 200:
                latencies.append(elapsed)
                for stage, ms in response.json()["timing_ms"].items():
                    stage_ms.setdefault(stage, []).append(ms)
            elif response.status_code == 503:
                retry_after.add(response.headers.get("retry-after", "(missing)"))

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        await client.post("/pose", files=files, data=data, headers=headers)  # warm-up, not counted
        started = time.perf_counter()
        await asyncio.gather(*(worker(client) for _ in range(concurrency)))
        wall = time.perf_counter() - started
    result = {"concurrency": concurrency, "requests": sum(statuses.values()), "statuses": statuses,
              "loadavg_1m": round(os.getloadavg()[0], 1),
              "wall_s": round(wall, 2), "ok_per_s": round(len(latencies) / wall, 2) if wall else 0.0}
    if latencies:
        cuts = statistics.quantiles(latencies, n=100, method="inclusive")
        result.update(p50_ms=round(cuts[49] * 1000, 1), p95_ms=round(cuts[94] * 1000, 1),
                      p99_ms=round(cuts[98] * 1000, 1))
        result["server_median_ms"] = {stage: round(statistics.median(v), 1) for stage, v in stage_ms.items()}
    if retry_after:
        result["retry_after"] = sorted(retry_after)
    return result


def percentiles(latencies: list[float]) -> dict:
    if len(latencies) < 2:
        return {"requests": len(latencies)}
    cuts = statistics.quantiles(latencies, n=100, method="inclusive")
    return {"requests": len(latencies), "p50_ms": round(cuts[49] * 1000, 1), "p99_ms": round(cuts[98] * 1000, 1)}


def soak(client: httpx.Client, pid: int | None, requests: int, time_limit_s: float, concurrency: int = 2) -> dict:
    """``requests`` /pose calls from ``concurrency`` threads; the server's RSS every 500. Growth is measured
    from the sample after the first 10 % (warm-up: arenas, caches) to the last."""
    from concurrent.futures import ThreadPoolExecutor

    files, data = query_request()
    samples: list[tuple[int, float | None]] = [(0, rss_mb(pid))]
    statuses: dict[int, int] = {}
    deadline = time.monotonic() + time_limit_s
    done = 0

    def one(_: int) -> int:
        return client.post("/pose", files=files, data=data).status_code

    with ThreadPoolExecutor(concurrency) as pool:
        while done < requests and time.monotonic() < deadline:
            batch = min(500, requests - done)
            for status in pool.map(one, range(batch)):
                statuses[status] = statuses.get(status, 0) + 1
            done += batch
            samples.append((done, rss_mb(pid)))
            print(f"  {done} requests: RSS {samples[-1][1]:.0f} MB", flush=True)
    warm = next((mb for count, mb in samples if count >= requests // 10), samples[-1][1])
    last = samples[-1][1]
    return {"requests": done, "statuses": statuses, "rss_start_mb": samples[0][1], "rss_after_warmup_mb": warm,
            "rss_end_mb": last, "growth_after_warmup_pct": round(100 * (last - warm) / warm, 2) if warm else None}


def during_build(client: httpx.Client, headers: dict, requests: int, time_limit_s: float) -> dict:
    """p50/p99 of /pose at concurrency 1 on an idle server, then while the driller is built (default set)."""
    files, data = query_request()

    def timed(count: int, until=lambda: False) -> list[float]:
        latencies = []
        deadline = time.monotonic() + time_limit_s
        while len(latencies) < count and time.monotonic() < deadline and not until():
            started = time.perf_counter()
            response = client.post("/pose", files=files, data=data)
            if response.status_code == 200:
                latencies.append(time.perf_counter() - started)
        return latencies

    timed(5)  # warm-up
    idle = timed(requests)
    mesh = (LMO / "models" / "obj_000008.ply").read_bytes()
    created = client.post("/objects", headers=headers, files={"mesh": ("driller.ply", mesh)},
                          data={"name": "contention-driller"})
    created.raise_for_status()
    object_id, started = created.json()["id"], time.monotonic()
    state = {"status": "queued", "checked": 0.0}

    def built() -> bool:
        if time.monotonic() - state["checked"] > 0.5:
            state["status"] = client.get(f"/objects/{object_id}", headers=headers).json()["status"]
            state["checked"] = time.monotonic()
        return state["status"] in ("ready", "failed")

    busy = timed(10 ** 6, until=built)
    while not built():
        time.sleep(0.5)
    build_s = time.monotonic() - started
    client.delete(f"/objects/{object_id}", headers=headers)
    return {"idle": percentiles(idle), "while_building": percentiles(busy), "build_status": state["status"],
            "build_s_with_requests": round(build_s, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="target a running server (loopback only) instead of starting one")
    parser.add_argument("--token", default=TOKEN, help="admin token of the target server")
    parser.add_argument("--pid", type=int, help="server pid for RSS when --url is used")
    parser.add_argument("--data-dir", type=Path, default=REPO_ROOT / "runs" / "load_test_data")
    parser.add_argument("--requests", type=int, default=60, help="requests per concurrency level")
    parser.add_argument("--phase-time-s", type=float, default=90.0, help="wall-clock cap per phase")
    parser.add_argument("--overload-concurrency", type=int, default=96)
    parser.add_argument("--build-timeout-s", type=float, default=1800.0)
    parser.add_argument("--crop", action="store_true", help="post 224x224 crops instead of the full 640x480 image")
    parser.add_argument("--crop-box", action="store_true", help="with --crop: send the whole crop as the box")
    parser.add_argument("--soak", type=int, metavar="N", help="instead: N requests, the server's RSS every 500")
    parser.add_argument("--during-build", action="store_true",
                        help="instead: p50/p99 idle, then while a mesh with the default template set builds")
    args = parser.parse_args(argv)
    QUERY_MODE["mode"] = "crop" if args.crop else "full"
    QUERY_MODE["crop_box"] = bool(args.crop_box)

    process = None
    if args.url:
        host = urlparse(args.url).hostname
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise SystemExit(f"load tests run on loopback only, not {host!r}")
        url, pid = args.url.rstrip("/"), args.pid
    else:
        args.data_dir.mkdir(parents=True, exist_ok=True)
        port = free_port()
        process = start_server(args.data_dir, port, args.data_dir / "server.log")
        url, pid = f"http://127.0.0.1:{port}", process.pid
    headers = {"Authorization": f"Bearer {args.token}"}
    try:
        with httpx.Client(base_url=url, timeout=120) as client:
            objects = ensure_objects(client, headers, args.build_timeout_s)
            settings_note = f"{len(objects)} objects × {sorted({o['template_count'] for o in objects})} templates " \
                            f"(views {sorted({o['views'] for o in objects})}, in-plane step " \
                            f"{sorted({o['inplane_step_deg'] for o in objects})}°)"
        print(settings_note, flush=True)
        print(f"host: {os.cpu_count()} CPUs, load average {os.getloadavg()} before measuring", flush=True)
        if args.soak or args.during_build:
            with httpx.Client(base_url=url, timeout=120) as client:
                if args.soak:
                    print("soak:", json.dumps(soak(client, pid, args.soak, 3600.0)), flush=True)
                else:
                    result = during_build(client, headers, args.requests, args.phase_time_s)
                    print("during build:", json.dumps(result), flush=True)
            return 0
        rss_before = rss_mb(pid)
        results = []
        for concurrency in (1, 4, 16):
            result = asyncio.run(run_phase(url, concurrency, args.requests, args.phase_time_s, {}))
            results.append(result)
            print(json.dumps(result), flush=True)
        overload = asyncio.run(run_phase(url, args.overload_concurrency, args.overload_concurrency * 3,
                                         args.phase_time_s, {}))
        print("overload:", json.dumps(overload), flush=True)
        rss_after = rss_mb(pid)
        print(f"server RSS: before load {rss_before and round(rss_before)} MB, "
              f"after {rss_after and round(rss_after)} MB")
        shed = overload["statuses"].get(503, 0)
        print(f"shed under overload: {shed} of {overload['requests']} answered 503, "
              f"Retry-After {overload.get('retry_after')}")
        return 0
    finally:
        if process is not None:
            process.send_signal(signal.SIGTERM)
            process.wait(60)


if __name__ == "__main__":
    raise SystemExit(main())
