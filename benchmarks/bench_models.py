"""Per-image feature latency: ONNX Runtime (2 intra-op threads) vs torch eager (2 threads), batch 1 and 8.

    .venv/bin/python benchmarks/bench_models.py [--pairs effnet-lite0:cwa,...] [--repeats 20] [--opt-level all]

Each pair is exported to a temporary folder with the seeded initialisation (weights do not change the cost).
``--models models/default,models/effnet-lite0-none --pairs ''`` times existing model folders instead (an int8 one
too), through the service's FeatureModel.
Prints median and best wall ms/image over `repeats` timed runs after 3 warm-up runs (the best is the less
noisy figure on a shared machine, the median what a caller sees), the CPU ms/image divided by the thread
count (an estimate of the idle-machine wall time when the machine is loaded), and the best ORT wall time of
the backbone and aggregator graphs alone. Targets: effnet-lite0 + CWA <= 30 ms/image at
batch 1 in ORT, and ORT never slower than torch eager.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_PAIRS = ("effnet-lite0:none,effnet-lite0:va,effnet-lite0:na,effnet-lite0:cwa,"
                 "sd15-tiny:cwa,dinov2-tiny:cwa")
OPT_LEVELS = {"basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED", "all": "ORT_ENABLE_ALL"}


def _time_ms(fn, repeats: int) -> tuple[float, float, float]:
    """(median wall ms, best wall ms, median CPU ms) per call. CPU time (all threads of this process) is
    hardly inflated by other processes competing for the cores, so on a loaded machine CPU ms / threads
    estimates the wall time an idle machine would give (for work that parallelises well)."""
    for _ in range(3):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - start) * 1000)
        cpu.append((time.process_time() - start_cpu) * 1000)
    return statistics.median(wall), min(wall), statistics.median(cpu)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", default=DEFAULT_PAIRS, help="comma-separated backbone:aggregator")
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--opt-level", choices=OPT_LEVELS, default="all", help="ORT graph optimisation level")
    parser.add_argument("--models", default="",
                        help="comma-separated model folders (e.g. models/default), timed as the service runs them: "
                             "FeatureModel.embed, preprocessing and L2 norm included, its own ORT options")
    args = parser.parse_args()

    import numpy as np
    import onnxruntime as ort
    import torch

    from model_export.aggregators import build_aggregator
    from model_export.backbones import build_backbone
    from model_export.export import export_model
    from service.inference.onnx_model import FeatureModel

    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    print(f"threads {args.threads}, ORT {ort.__version__} {OPT_LEVELS[args.opt_level]}, torch {torch.__version__}, "
          f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    header = f"{'model':20s} {'batch':>5s} {'ORT median':>11s} {'ORT best':>9s} {'ORT cpu/thr':>12s} " \
             f"{'torch median':>13s} {'torch best':>11s} {'torch cpu/thr':>14s}  {'ORT backbone/agg':>17s}"
    print(header)
    print("-" * len(header))
    for model_path in filter(None, args.models.split(",")):
        model = FeatureModel.load(model_path, intra_threads=args.threads)
        size = model.input_size
        for batch in batches:
            crops = np.random.default_rng(0).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
            median, best, cpu = _time_ms(lambda: model.embed(crops, batch), args.repeats)
            print(f"{Path(model_path).name:20s} {batch:5d} {median / batch:11.2f} {best / batch:9.2f} "
                  f"{cpu / args.threads / batch:12.2f} {'-':>13s} {'-':>11s} {'-':>14s}", flush=True)
    backbones = {}
    with tempfile.TemporaryDirectory() as tmp:
        for pair in filter(None, args.pairs.split(",")):
            backbone_name, kind = pair.split(":")
            if backbone_name not in backbones:
                backbones[backbone_name] = build_backbone(backbone_name)
            backbone = backbones[backbone_name]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model_dir = export_model(backbone_name, kind, Path(tmp) / pair.replace(":", "-"), backbone=backbone)
            manifest = json.loads((model_dir / "manifest.json").read_text())
            options = ort.SessionOptions()
            options.intra_op_num_threads = args.threads
            options.inter_op_num_threads = 1
            options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, OPT_LEVELS[args.opt_level])
            sessions = [ort.InferenceSession(str(model_dir / g), options, providers=["CPUExecutionProvider"])
                        for g in manifest["graphs"]]
            aggregator = build_aggregator(kind, seed=0, **manifest["aggregator_args"])
            size = manifest["input_size"]
            for batch in batches:
                image = np.random.default_rng(0).standard_normal((batch, 3, size, size)).astype(np.float32)
                features = {}

                def run_backbone():
                    outputs = sessions[0].run(None, {"image": image})
                    features.update({o.name: v for o, v in zip(sessions[0].get_outputs(), outputs)})

                def run_aggregator():
                    sessions[1].run(None, {i.name: features[i.name] for i in sessions[1].get_inputs()})

                def run_chain():
                    run_backbone()
                    run_aggregator()

                tensor = torch.from_numpy(image)

                def run_torch():
                    with torch.inference_mode():
                        aggregator(*backbone(tensor))

                ort_median, ort_best, ort_cpu = _time_ms(run_chain, args.repeats)
                _, backbone_best, _ = _time_ms(run_backbone, args.repeats)
                _, aggregator_best, _ = _time_ms(run_aggregator, args.repeats)
                torch_median, torch_best, torch_cpu = _time_ms(run_torch, args.repeats)
                threads = args.threads
                print(f"{pair:20s} {batch:5d} {ort_median / batch:11.2f} {ort_best / batch:9.2f} "
                      f"{ort_cpu / threads / batch:12.2f} {torch_median / batch:13.2f} {torch_best / batch:11.2f} "
                      f"{torch_cpu / threads / batch:14.2f}  {backbone_best / batch:8.2f} / "
                      f"{aggregator_best / batch:.2f}", flush=True)
    print("ms per image; the end load average was", f"{os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
