"""Benchmark offscreen rendering: views/s per backend, size and mesh, and RSS over long runs.

Usage:
    python benchmarks/bench_render.py                      # both backends, 224 and 512 px, 300 views each
    python benchmarks/bench_render.py --memory 10000       # 10,000 views through one RenderWorker per backend
    python benchmarks/bench_render.py --backend osmesa     # one backend only

Each backend runs in its own child process because the GL backend is fixed per process.
The dense mesh is the LM-O driller (``../shared/data/lmo_bop/models/obj_000008.ply`` from the repo root).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
DENSE_MESH = REPO_ROOT.parent / "shared/data/lmo_bop/models/obj_000008.ply"
BACKENDS = ("egl", "osmesa")
SIZES = (224, 512)
# The object fills about this fraction of the image width, as a template crop would.
FILL = 0.8
DISTANCE_IN_DIAMETERS = 3.0


def rss_mb() -> float:
    """Resident set size of this process in MB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("VmRSS not found in /proc/self/status")


def random_rotations(count: int, seed: int = 0) -> np.ndarray:
    """(count, 3, 3) uniformly random rotations (from normalised Gaussian quaternions)."""
    q = np.random.default_rng(seed).normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def load_meshes() -> dict:
    import trimesh

    from service.engine.render.mesh import load_mesh

    small = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    small.apply_scale([1.0, 0.6, 0.4])  # an ellipsoid, so views differ
    return {
        "small": load_mesh(small.export(file_type="ply"), file_type="ply", units="mm", name="ellipsoid"),
        "dense": load_mesh(DENSE_MESH),
    }


def camera_for(mesh, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), t_m2c_mm (3,)) that put the object in the middle, filling FILL of the image."""
    distance = DISTANCE_IN_DIAMETERS * mesh.diameter_mm
    focal = FILL * size * DISTANCE_IN_DIAMETERS
    K = np.array([[focal, 0.0, (size - 1) / 2], [0.0, focal, (size - 1) / 2], [0.0, 0.0, 1.0]])
    return K, np.array([0.0, 0.0, distance])


def throughput(backend: str, views: int) -> None:
    from service.engine.render.renderer import RenderWorker

    meshes = load_meshes()
    print(f"[{backend}] RSS before any rendering: {rss_mb():.0f} MB", flush=True)
    worker = RenderWorker(backend=backend)
    print(f"[{backend}] backend in use: {worker.backend}", flush=True)
    rotations = random_rotations(views)
    for mesh_name, mesh in meshes.items():
        for size in SIZES:
            K, t = camera_for(mesh, size)
            worker.render_views(mesh, rotations[:2], t, K, size, size)  # context, upload, shaders
            before = rss_mb()
            start = time.perf_counter()
            results = worker.render_views(mesh, rotations, t, K, size, size)
            seconds = time.perf_counter() - start
            fill = np.mean([r.mask.mean() for r in results])
            del results
            print(
                f"[{backend}] {mesh_name:5s} ({len(mesh.trimesh.faces):6d} faces) {size:3d} px: "
                f"{views / seconds:6.1f} views/s  ({views} views, {seconds:5.1f} s, mask fill {fill:.2f})  "
                f"RSS {before:.0f} -> {rss_mb():.0f} MB",
                flush=True,
            )
    worker.close()


def memory(backend: str, total: int, mesh_name: str, size: int, chunk: int = 100) -> None:
    from service.engine.render.renderer import RenderWorker

    mesh = load_meshes()[mesh_name]
    K, t = camera_for(mesh, size)
    worker = RenderWorker(backend=backend)
    print(f"[{backend}] {mesh_name} mesh, {size} px, recycle_every={worker.recycle_every}; "
          f"RSS at start {rss_mb():.0f} MB", flush=True)
    start = time.perf_counter()
    done = 0
    while done < total:
        count = min(chunk, total - done)
        worker.render_views(mesh, random_rotations(count, seed=done), t, K, size, size)
        done += count
        if done % 1000 == 0 or done == total:
            print(f"[{backend}] {done:6d} views  RSS {rss_mb():6.0f} MB  "
                  f"({done / (time.perf_counter() - start):.1f} views/s)", flush=True)
    worker.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=BACKENDS, help="one backend only (default: each, one process each)")
    parser.add_argument("--views", type=int, default=300, help="views per (mesh, size) in throughput mode")
    parser.add_argument("--memory", type=int, metavar="N", help="render N views through one RenderWorker instead")
    parser.add_argument("--mesh", choices=("small", "dense"), default="dense", help="mesh for --memory")
    parser.add_argument("--size", type=int, default=224, help="image size for --memory")
    parser.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.backend is None or not args._child:
        for backend in [args.backend] if args.backend else BACKENDS:
            child = [sys.executable, __file__, "--backend", backend, "--views", str(args.views), "--_child",
                     "--mesh", args.mesh, "--size", str(args.size)]
            if args.memory:
                child += ["--memory", str(args.memory)]
            if subprocess.run(child).returncode != 0:
                return 1
        return 0
    if args.memory:
        memory(args.backend, args.memory, args.mesh, args.size)
    else:
        throughput(args.backend, args.views)
    return 0


if __name__ == "__main__":
    sys.exit(main())
