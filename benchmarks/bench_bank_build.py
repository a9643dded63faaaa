"""Time to build one object's template bank with the default template set (render + crop + embed).

Rendering and cropping run a chunk / a view ahead of the embedding, so the stage times overlap: the total
is the wall time.

Usage: python benchmarks/bench_bank_build.py [MESH ...] (default: the four LM-O meshes in ../shared)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from service.config import Settings
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker
from service.engine.render.templates import TemplateSpec
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine

LMO_MODELS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo_bop" / "models"


def main() -> None:
    meshes = [Path(p) for p in sys.argv[1:]] or sorted(LMO_MODELS.glob("obj_*.ply"))
    settings = Settings()
    engine = PoseEngine(FeatureModel.load(settings.model), settings)
    spec = TemplateSpec(views=settings.views, inplane_step_deg=settings.inplane_step_deg,
                        render_size=settings.render_size, crop_margin=settings.crop_margin)
    worker = RenderWorker(backend=settings.render_backend)
    print(f"model {engine.model.name}, spec {settings.views} x {settings.inplane_step_deg:g} deg, "
          f"backend {settings.render_backend}")
    print("| mesh | faces | templates | render s (overlapped) | embed s | total s |")
    print("|---|---|---|---|---|---|")
    for path in meshes:
        mesh = load_mesh(path)
        start = time.perf_counter()
        bank, _ = engine.build_bank(mesh, spec, worker)
        total = time.perf_counter() - start
        print(f"| {path.stem} | {len(mesh.trimesh.faces)} | {len(bank)} | {bank.meta['render_s']:.1f} | "
              f"{bank.meta['embed_s']:.1f} | {total:.1f} |", flush=True)
    worker.close()


if __name__ == "__main__":
    main()
