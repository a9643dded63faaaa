"""Choose the pose refinement's settings (``refine_candidates``, ``refine_temperature``, ``refine_radius_deg``)
on synthetic validation renders, never on LM-O.

Reads a cached training dataset (``posebank train`` builds it under cache/data-*): its validation split has
held-out objects, augmented queries with known crop-frame poses and every object's full template bank.
Scores each query exhaustively against its own object's templates with the untrained features of one
backbone layer (the default model's), then prints Acc15 and the median error of the refined pose for a
grid of settings, best first. Usage:
    python benchmarks/tune_refinement.py cache/data-bcfc56013d3ed6e0 [--layer 2]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from model_export.data import load_dataset
from service.engine.geometry.rotations import geodesic_deg, refine_rotation
from service.engine.match.matching import DEFAULT_THRESHOLD, exact_scores, l2_normalise

TOP = 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="cached dataset folder (cache/data-<key>)")
    parser.add_argument("--layer", type=int, default=2, help="backbone layer = the untrained model's (stride 16)")
    args = parser.parse_args()
    val = load_dataset(args.data).val
    queries = val.query_features[args.layer].astype(np.float32)
    templates = val.template_features[args.layer].astype(np.float32)
    queries = l2_normalise(queries.transpose(0, 2, 3, 1).reshape(len(queries), -1, queries.shape[1]))
    templates = l2_normalise(templates.transpose(0, 2, 3, 1).reshape(len(templates), -1, templates.shape[1]))
    masks = val.template_mask.reshape(len(templates), -1)
    ranked = []
    for q in range(len(queries)):
        rows = np.nonzero(val.template_object == val.query_object[q])[0]
        scores = exact_scores(queries[q], templates[rows], masks[rows], DEFAULT_THRESHOLD)
        order = np.argsort(-scores)[:TOP]
        ranked.append((rows[order], scores[order]))

    def errors(candidates: int, temperature: float, radius: float) -> np.ndarray:
        out = []
        for q, (rows, scores) in enumerate(ranked):
            R = refine_rotation(val.template_R[rows[:candidates]], scores[:candidates], 0, temperature, radius)
            out.append(float(geodesic_deg(R, val.query_R[q])))
        return np.array(out)

    print(f"{len(queries)} synthetic validation queries, {len(set(val.template_object))} objects, "
          f"{len(templates)} templates, layer {args.layer}")
    plain = errors(1, 1.0, 0.0)
    print(f"best template as is: Acc15 {100 * (plain < 15).mean():.1f} %, median {np.median(plain):.1f} deg")
    rows = []
    for candidates, temperature, radius in itertools.product((3, 5, 10, 20), (0.005, 0.01, 0.02, 0.05), (25, 35, 50)):
        e = errors(candidates, temperature, radius)
        rows.append((100 * (e < 15).mean(), -np.median(e), candidates, temperature, radius))
    print("| candidates | temperature | radius deg | Acc15 % | median deg |")
    print("|---|---|---|---|---|")
    for acc, neg_median, candidates, temperature, radius in sorted(rows, reverse=True):
        print(f"| {candidates} | {temperature} | {radius} | {acc:.1f} | {-neg_median:.1f} |")


if __name__ == "__main__":
    main()
