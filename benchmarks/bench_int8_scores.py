"""How far the exact stage's int8 rows (bank format 2) move the paper's score from the float16 descriptors of
a format-1 bank: every template of each given bank scored against real LM-O queries of its object, both ways.

Prints per bank the largest and mean |score difference|, and how often both pick the same best template.

Usage: python benchmarks/bench_int8_scores.py --banks OBJ_ID=FORMAT1_NPZ ... [--queries 50]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.bench_many_objects import real_queries
from service.config import Settings
from service.engine.match.bank import TemplateBank, compact_bank
from service.engine.match.matching import exact_scores
from service.inference.onnx_model import FeatureModel


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--banks", nargs="+", required=True, help="OBJ_ID=path of a format-1 (dense) bank")
    parser.add_argument("--queries", type=int, default=50)
    args = parser.parse_args()
    settings = Settings()
    model = FeatureModel.load(settings.model)
    print("| object | queries | max abs difference | mean abs difference | same best template |")
    print("|---|---|---|---|---|")
    for item in args.banks:
        obj_id, path = item.split("=", 1)
        with np.load(Path(path), allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta_json"]).decode())
            dense = TemplateBank(data["descriptors"], data["masks"], data["R_m2c"], data["view_index"],
                                 data["inplane_deg"], data["boxes"], meta)
        compact = compact_bank(dense)
        queries, _ = real_queries(model, settings, [int(obj_id)], args.queries)
        n, h, w, d = dense.descriptors.shape
        flat, masks = dense.descriptors.reshape(n, h * w, d), dense.masks.reshape(n, -1)
        differences, same = [], []
        for query in queries:
            q = query.reshape(-1, d)
            reference = exact_scores(q, flat, masks, settings.match_threshold)
            quantised = compact.prepared.masked.scores(q, settings.match_threshold)
            differences.append(np.abs(quantised - reference))
            same.append(int(np.argmax(quantised)) == int(np.argmax(reference)))
        every = np.concatenate(differences)
        print(f"| {obj_id} | {len(queries)} | {every.max():.4f} | {every.mean():.5f} | {np.mean(same) * 100:.0f} % |",
              flush=True)


if __name__ == "__main__":
    main()
