"""How close the nearest template comes to any rotation, per viewpoint level and in-plane step.

Prints, for random rotations (uniform on SO(3)), the geodesic distance to the nearest template pose:
the share within 10 and 15 degrees, the mean and the worst case. This is the ceiling template matching
can reach with perfect features, and why the default template set is full-1 x 20 deg.
Usage: python benchmarks/template_coverage.py [--samples 2000]
"""

from __future__ import annotations

import argparse

import numpy as np

from service.engine.geometry.rotations import quat_to_rotmat
from service.engine.geometry.viewpoints import inplane_angles, template_rotations, view_directions, view_rotations


def nearest_template_error_deg(queries: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """(Q, 3, 3) and (T, 3, 3) rotations → (Q,) degrees to the nearest template."""
    best_trace = np.einsum("qij,tij->qt", queries, templates).max(axis=1)
    return np.rad2deg(np.arccos(np.clip((best_trace - 1) / 2, -1, 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000)
    args = parser.parse_args()
    queries = quat_to_rotmat(np.random.default_rng(0).standard_normal((args.samples, 4)))
    print("| views | in-plane step | templates | within 10° | within 15° | mean | max |")
    print("|---|---|---|---|---|---|---|")
    for level in (1, 2):
        for step in (15, 20, 30, 45):
            templates = template_rotations(view_rotations(view_directions(level, "full")), inplane_angles(step))
            err = nearest_template_error_deg(queries, templates)
            print(f"| full-{level} | {step}° | {len(templates)} | {np.mean(err < 10) * 100:.1f}% | "
                  f"{np.mean(err < 15) * 100:.1f}% | {err.mean():.1f}° | {err.max():.1f}° |")


if __name__ == "__main__":
    main()
