"""``posebank render MESH --views upper-2 --size 224 --out DIR``: template PNGs, masks and templates.json.

Writes ``DIR/rgb/NNNNNN.png`` (the model-sized crop), ``DIR/mask/NNNNNN.png`` and ``DIR/templates.json``
with, per template, the object→camera rotation (OpenCV axes, row-major), view index, in-plane angle
(degrees, counter-clockwise image rotation) and the silhouette box in the render.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from service.config import Settings
from service.engine.geometry.viewpoints import inplane_angles, template_rotations
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker
from service.engine.render.templates import TemplateSpec, iter_template_crops, render_setup
from service.errors import PosebankError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    settings = Settings()
    parser.add_argument("mesh", type=Path, help="PLY, OBJ, STL, GLB or GLTF file")
    parser.add_argument("--views", default="upper-2", help="upper-L or full-L (default upper-2: 301 views)")
    parser.add_argument("--size", type=int, default=224, help="crop side in pixels (default 224)")
    parser.add_argument("--inplane-step", type=float, default=360.0,
                        help="in-plane copies every this many degrees (default 360: none)")
    parser.add_argument("--units", choices=["mm", "cm", "m"], default=None, help="mesh units (default: inferred)")
    parser.add_argument("--render-size", type=int, default=settings.render_size)
    parser.add_argument("--backend", choices=["egl", "osmesa"], default=settings.render_backend)
    parser.add_argument("--out", type=Path, required=True, help="output folder")


def main(args: argparse.Namespace) -> int:
    try:
        mesh = load_mesh(args.mesh, units=args.units)
        spec = TemplateSpec(views=args.views, inplane_step_deg=args.inplane_step, render_size=args.render_size,
                            crop_size=args.size)
    except PosebankError as exc:
        print(f"posebank render: {exc.message}")
        return 2
    setup = render_setup(spec, mesh.diameter_mm)
    worker = RenderWorker(backend=args.backend)
    try:
        renders = worker.render_views(mesh, setup.R_m2c, np.array([0.0, 0.0, setup.distance_mm]), setup.K,
                                      setup.size, setup.size)
    finally:
        worker.close()
    (args.out / "rgb").mkdir(parents=True, exist_ok=True)
    (args.out / "mask").mkdir(parents=True, exist_ok=True)
    R_all = template_rotations(setup.R_m2c, inplane_angles(spec.inplane_step_deg))
    records, index = [], 0
    for view, crops in iter_template_crops(renders, setup, spec):
        for crop, mask, angle, box in zip(crops.crops, crops.masks, crops.angles, crops.boxes):
            name = f"{index:06d}.png"
            cv2.imwrite(str(args.out / "rgb" / name), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(args.out / "mask" / name), mask.astype(np.uint8) * 255)
            records.append({"index": index, "file": f"rgb/{name}", "mask": f"mask/{name}", "view": view,
                            "inplane_deg": float(angle), "R_m2c": R_all[index].reshape(-1).round(9).tolist(),
                            "box_render": [float(v) for v in box]})
            index += 1
    meta = {"mesh": str(args.mesh), "diameter_mm": mesh.diameter_mm, "units": mesh.source_units,
            "spec": spec.to_dict(), "K_render": setup.K.tolist(), "distance_mm": setup.distance_mm,
            "conventions": "R_m2c object->camera, OpenCV axes, row-major; in-plane = counter-clockwise image "
                           "rotation a, R = Rz(-a) @ R_view", "templates": records}
    (args.out / "templates.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {len(records)} templates to {args.out}")
    return 0
