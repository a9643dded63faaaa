"""Where a bbox-protocol report's pose errors come from: error bins per object, and the axis of each big miss.

For every query with the right class, bins the rotation error (< 15°, 15–30, 30–60, 60–120, ≥ 120°); for the
misses of at least 120°, the axis of the error rotation ``R_gt.T @ R_pred`` in the object's own frame, and
how many of them turn about an object axis (within 25°; e.g. a 180° turn about z is a front/back flip of an
object that is nearly mirror-symmetric about a plane containing z). Usage:
    python benchmarks/error_analysis.py runs/report-bbox.json --dataset ../shared/data/lmo_bop
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model_export import bop
from service.engine.geometry.rotations import rotmat_to_quat

BINS = [0, 15, 30, 60, 120, 181]
AXIS_TOLERANCE_DEG = 25.0


def rotation_axis(R: np.ndarray) -> np.ndarray:
    """Unit axis of a rotation, from its quaternion (well defined up to 180°; identity: +z)."""
    vector = rotmat_to_quat(R)[1:]
    norm = np.linalg.norm(vector)
    return vector / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path)
    parser.add_argument("--dataset", type=Path, required=True)
    args = parser.parse_args()
    report = json.loads(args.report.read_text())
    if report["protocol"] != "bbox" or "R_m2c" not in report["queries"][0]:
        raise SystemExit("needs a bbox-protocol report with per-query rotations (posebank eval, this version)")
    gt = {inst.key: inst.R_m2c for inst in bop.load_instances(args.dataset)}
    right = [q for q in report["queries"] if q["pred_obj"] == q["obj_id"]]
    print(f"{args.report.name}: {len(report['queries'])} queries, {len(right)} with the right class")
    print("| object | right class | " + " | ".join(f"{a}–{b}°" for a, b in zip(BINS[:-1], BINS[1:])) +
          " | ≥120° about object x / y / z |")
    print("|---" * (len(BINS) + 2) + "|")
    for obj in sorted({q["obj_id"] for q in right}):
        mine = [q for q in right if q["obj_id"] == obj]
        counts = np.histogram([q["error_deg"] for q in mine], BINS)[0]
        about = np.zeros(3, int)
        for q in mine:
            if q["error_deg"] < 120:
                continue
            axis = rotation_axis(gt[q["key"]].T @ np.array(q["R_m2c"]).reshape(3, 3))
            closest = int(np.argmax(np.abs(axis)))
            if np.degrees(np.arccos(min(1.0, abs(axis[closest])))) <= AXIS_TOLERANCE_DEG:
                about[closest] += 1
        print(f"| {obj} | {len(mine)} | " + " | ".join(str(c) for c in counts) + f" | {about[0]} / {about[1]} / {about[2]} |")


if __name__ == "__main__":
    main()
