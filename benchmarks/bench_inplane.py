"""In-plane method: accuracy and cost of template sets (views x in-plane copies) on held-out renders.

For each mesh and template set, builds the bank through the engine (timed), renders queries at random
full-sphere rotations and off-axis positions in a 640x480 LM-like camera, estimates with K and reports
class-free pose accuracy (geodesic error < 15 deg), median error, matching time, and how often the
two-stage shortlist picks the same template as exhaustive scoring. Usage:
    python benchmarks/bench_inplane.py --model models/default --queries 40 MESH [MESH ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from service.config import Settings
from service.engine.geometry.crop import mask_bbox
from service.engine.geometry.rotations import geodesic_deg, quat_to_rotmat
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker
from service.engine.render.templates import TemplateSpec
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
SETS = [("full-1", 30.0), ("full-1", 20.0), ("full-2", 30.0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("meshes", nargs="+", type=Path)
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--sets", nargs="*", default=[f"{v}@{s:g}" for v, s in SETS])
    args = parser.parse_args()
    model = FeatureModel.load(args.model)
    worker = RenderWorker()
    print(f"model {model.name} ({model.hash[:12]}), {args.queries} queries per mesh")
    print("| mesh | templates | set | build s (render + embed) | Acc15 | median err | match ms | shortlist = exhaustive |")
    print("|---|---|---|---|---|---|---|---|")
    for mesh_path in args.meshes:
        mesh = load_mesh(mesh_path)
        rng = np.random.default_rng(0)
        rotations = quat_to_rotmat(rng.standard_normal((args.queries, 4)))
        positions = np.stack([rng.uniform(-150, 150, args.queries), rng.uniform(-100, 100, args.queries),
                              rng.uniform(650, 1100, args.queries)], axis=1)
        queries = []
        for R, t in zip(rotations, positions):
            r = worker.render_views(mesh, R[None], t, K_LM, 640, 480)[0]
            queries.append((r.rgb, mask_bbox(r.mask), R))
        for item in args.sets:
            views, step = item.split("@")
            engine = PoseEngine(model, Settings())
            exhaustive = PoseEngine(model, Settings(shortlist=0))
            start = time.perf_counter()
            bank, _ = engine.build_bank(mesh, TemplateSpec(views=views, inplane_step_deg=float(step)), worker)
            build_s = time.perf_counter() - start
            engine.add_bank("m", mesh.name, bank)
            exhaustive.add_bank("m", mesh.name, bank)
            errors, match_ms, same = [], [], 0
            for rgb, box, R in queries:
                est = engine.estimate(rgb, bbox=box, K=K_LM)
                errors.append(geodesic_deg(est.best.R_m2c, R))
                match_ms.append(est.timing_ms["match"])
                same += exhaustive.estimate(rgb, bbox=box, K=K_LM).best.template_index == est.best.template_index
            errors = np.array(errors)
            print(f"| {mesh_path.stem} | {len(bank)} | {views} x {step}° | {build_s:.1f} ({bank.meta['render_s']:.1f} + "
                  f"{bank.meta['embed_s']:.1f}) | {np.mean(errors < 15) * 100:.0f}% | {np.median(errors):.1f}° | "
                  f"{np.median(match_ms):.2f} | {same}/{len(queries)} |", flush=True)
    worker.close()


if __name__ == "__main__":
    main()
