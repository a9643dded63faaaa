"""Cost of the render-and-compare refinement (service/engine/pose/refinement.py): each stage of one pass, one
refinement at 1, 2 and 3 passes, and the engine's ``refine`` per hypothesis.

Each mesh is placed at a fixed pose in front of a 640×480 camera over a smooth colour backdrop, and refined from
that pose perturbed by 5° and 10 mm; the render is the service's (pyrender through a RenderWorker, its own
thread, as the engine renders). Numbers are medians over ``--repeat`` runs.

Usage: python benchmarks/bench_refinement.py [MESH ...] [--repeat N] [--size S]
(default meshes: the four LM-O meshes in ../shared)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from service.config import Settings
from service.engine.geometry.rotations import geodesic_deg
from service.engine.pose.correspondence import pnp_pose
from service.engine.pose.refinement import RefinementConfig, agreement, crop_image, flow_pairs, pose_crop, refine_pose
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker

LMO_MODELS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo_bop" / "models"
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
R_TRUE = cv2.Rodrigues(np.array([0.5, -0.8, 0.3]))[0]
T_TRUE = np.array([20.0, -15.0, 900.0])


def median_ms(run, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        run()
        times.append(time.perf_counter() - started)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("meshes", nargs="*", type=Path)
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--size", type=int, default=Settings().render_refine_size)
    args = parser.parse_args()
    meshes = args.meshes or sorted(LMO_MODELS.glob("obj_*.ply"))
    settings = Settings()
    worker = RenderWorker(settings.render_backend)
    config = RefinementConfig(size=args.size, margin=settings.render_refine_margin,
                              pixel_step=settings.render_refine_pixel_step, inlier_px=settings.render_refine_inlier_px)
    backdrop = cv2.resize(np.random.default_rng(7).integers(0, 255, (12, 16, 3), dtype=np.uint8), (640, 480),
                          interpolation=cv2.INTER_CUBIC)
    R_start = cv2.Rodrigues(np.array([0.05, 0.06, -0.03]) / np.linalg.norm([0.05, 0.06, -0.03]) * np.deg2rad(5))[0] \
        @ R_TRUE
    t_start = T_TRUE + np.array([6.0, -5.0, 6.0]) * 10 / np.linalg.norm([6.0, -5.0, 6.0])
    print(f"render backend {worker.backend}, crop {args.size} px, pixel step {config.pixel_step}, "
          f"median of {args.repeat}")
    print("mesh | faces | render | crop | flow + pairs | PnP | agreement | 1 pass | 2 passes | 3 passes | "
          "passes run (of 3) | error before → after (deg, mm)")
    try:
        for path in meshes:
            mesh = load_mesh(path, units="mm")
            points = np.asarray(mesh.trimesh.vertices)[::max(1, len(mesh.trimesh.vertices) // 2000)]
            scene = worker.render_views(mesh, R_TRUE[None], T_TRUE, K, 640, 480)[0]
            image = np.where(scene.mask[..., None], scene.rgb, backdrop).astype(np.uint8)

            def render(R, t, camera, size):
                result = worker.render_views(mesh, R[None], t, camera, size, size)[0]
                return result.rgb, result.depth

            camera = pose_crop(K, R_start, t_start, points, config.size, config.margin)
            crop = crop_image(image, camera)
            rgb, depth = render(R_start, t_start, camera.K, config.size)
            pairs = flow_pairs(rgb, depth, crop, camera.K, R_start, t_start, config.pixel_step)
            stage = {
                "render": median_ms(lambda: render(R_start, t_start, camera.K, config.size), args.repeat),
                "crop": median_ms(lambda: crop_image(image, camera), args.repeat),
                "flow": median_ms(lambda: flow_pairs(rgb, depth, crop, camera.K, R_start, t_start, config.pixel_step),
                                  args.repeat),
                "pnp": median_ms(lambda: pnp_pose(*pairs, camera.K, R_start, t_start, config.inlier_px), args.repeat),
                "agreement": median_ms(lambda: agreement(rgb, depth, crop), args.repeat),
            }
            whole = {}
            for passes in (1, 2, 3):
                chosen = RefinementConfig(**{**config.__dict__, "passes": passes})
                whole[passes] = median_ms(lambda chosen=chosen: refine_pose(image, K, R_start, t_start, points,
                                                                            render, chosen), args.repeat)
            out = refine_pose(image, K, R_start, t_start, points, render, RefinementConfig(**{**config.__dict__,
                                                                                              "passes": 3}))
            before = (geodesic_deg(R_start, R_TRUE), float(np.linalg.norm(t_start - T_TRUE)))
            after = (geodesic_deg(out.R_m2c, R_TRUE), float(np.linalg.norm(out.t_m2c_mm - T_TRUE)))
            print(f"{path.name} | {len(mesh.trimesh.faces)} | {stage['render']:.1f} | {stage['crop']:.2f} | "
                  f"{stage['flow']:.1f} | {stage['pnp']:.1f} | {stage['agreement']:.1f} | {whole[1]:.1f} | "
                  f"{whole[2]:.1f} | {whole[3]:.1f} | {out.passes} | {before[0]:.1f}, {before[1]:.1f} → "
                  f"{after[0]:.2f}, {after[1]:.2f}")
        print("per hypothesis: one refinement (the passes columns); the engine refines render_refine_hypotheses of "
              "them one after another, so n hypotheses cost n times that")
    finally:
        worker.close()


if __name__ == "__main__":
    main()
