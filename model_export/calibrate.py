"""Fit the confidence calibration of a model on synthetic renders and store it in the model's manifest.

The engine gives every answer an evidence vector (``service.engine.pose.confidence.EVIDENCE``); this module
learns P(right object and rotation error < 15°) from it with a logistic model (through a small hidden layer
by default, ``--hidden-units 0`` for a linear one), on the synthetic
validation harness of ``model_export.synthetic_eval`` (held-out objects of the training split, never LM-O):

- answers to the rendered queries under the ``bbox`` and ``detector`` protocols (the engine's defaults), and to
  the ``bbox`` boxes without K (``crop``: the engine's crop-frame path, for clients without intrinsics);
- answers to *background* boxes cut from the same images where they overlap no object (never right).

It reports leave-one-object-out AUROC, expected calibration error and the coverage / accuracy kept at a few
thresholds, then (with ``--write``) fits on everything and writes the ``confidence`` block of
``manifest.json``. The graph hash does not cover the manifest's other keys, so banks stay valid. Usage::

    python -m model_export.calibrate --model models/default [--queries 100] [--occlusion heavy] [--write]

``models/default`` is fitted on ``--occlusion heavy`` renders (``scripts/build_default_model.sh``).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model_export.evaluate import background_box, jitter_box
from model_export.metrics import auroc, expected_calibration_error, kept_at_threshold
from model_export.synthetic_eval import (
    DEFAULT_CACHE,
    DISTANCE_RANGES,
    OCCLUSION_LEVELS,
    PROTOCOLS,
    WITHOUT_K,
    SyntheticQueries,
    answer_error_deg,
    prepare,
    split_sources,
)
from service.config import Settings
from service.engine.detect.confidence import DetectionCalibrator
from service.engine.logistic import fit_logistic, standardisation
from service.engine.pose.confidence import EVIDENCE, Calibrator
from service.engine.render.templates import TemplateSpec

logger = logging.getLogger(__name__)

# "crop" (synthetic_eval.WITHOUT_K): the bbox boxes without K, answered from another path, whose evidence a
# calibration fitted only with K misreads.
CALIBRATION_PROTOCOLS = ("bbox", "detector", "crop")
SAMPLE_FIELDS = ("evidence", "right", "group", "kind", "distance", "boxes_tried")
DEFAULT_FEATURES = EVIDENCE
RIGHT_DEG = 15.0
L2 = 1e-2  # ridge on the standardised weights: keeps the fit stable where two kinds of evidence move together
# The hidden layer's default, chosen by leave-one-object-out log loss on heavily occluded renders
# (docs/experiments.md): HIDDEN_UNITS tanh units a net, HIDDEN_SEEDS nets fitted from different starts and
# averaged (as one layer of HIDDEN_UNITS × HIDDEN_SEEDS units), each by full-batch Adam with weight decay.
HIDDEN_UNITS = 4
HIDDEN_SEEDS = 5
WEIGHT_DECAY = 1e-3
ADAM_STEPS = 3000
ADAM_RATE = 1e-2
GROUP_SIZE = 4  # objects registered together, as many as the LM-O dev set
# Training objects whose look repeats under rotation: without symmetry annotations their right answers would
# be counted wrong, and the calibration would learn that a confident symmetric match is a wrong one.
SYMMETRIC_TRAINING_OBJECTS = {"soccerball", "cone", "torus_textured", "jenga", "domino", "tray_textured", "table"}


@dataclass
class Samples:
    """Evidence (N, len(EVIDENCE)), whether each answer was right (N,), the object its query showed
    (N,; the background's image object too), its kind (protocol name or "background") and the camera
    distance range its query image was rendered at (a ``synthetic_eval.DISTANCE_RANGES`` name; "default"
    where not given, as in samples saved before the field existed), and how many boxes the engine's box
    search tried for the answer (0 where not recorded, in samples saved before the field existed)."""

    evidence: np.ndarray
    right: np.ndarray
    group: np.ndarray
    kind: np.ndarray
    distance: np.ndarray = field(default_factory=lambda: np.empty(0, "<U7"))
    boxes_tried: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))

    def __post_init__(self) -> None:
        if len(self.distance) != len(self.right):  # not given: every sample at the default range
            self.distance = np.full(len(self.right), "default")
        if len(self.boxes_tried) != len(self.right):
            self.boxes_tried = np.zeros(len(self.right), np.int64)

    def subset(self, keep: np.ndarray) -> Samples:
        return Samples(self.evidence[keep], self.right[keep], self.group[keep], self.kind[keep], self.distance[keep],
                       self.boxes_tried[keep])


def collect(engine, queries: dict[str, SyntheticQueries], protocols=CALIBRATION_PROTOCOLS,
            background_per_image: float = 0.5, seed: int = 0, distance: str = "default") -> Samples:
    """Every query's top answer under each protocol, plus background boxes on a share of the images
    (``distance``: the name of the range the images were rendered at, recorded with each sample)."""
    rng = np.random.default_rng(seed)
    evidence, right, group, kind, tried = [], [], [], [], []
    for protocol in protocols:
        with_k = protocol not in WITHOUT_K
        box_kind, jitter = PROTOCOLS[WITHOUT_K.get(protocol, protocol)]
        for name, q in queries.items():
            boxes = q.boxes_obj if box_kind == "obj" else q.boxes_visib
            for i in range(len(q.images)):
                estimate = engine.estimate(q.images[i], bbox=jitter_box(boxes[i], jitter, rng),
                                           K=q.K if with_k else None)
                best = estimate.best
                evidence.append(best.evidence)
                right.append(best.object_id == name and answer_error_deg(
                    best.R_m2c, q.R_m2c[i], q.K, estimate.crop_centre, with_k) < RIGHT_DEG)
                group.append(name)
                kind.append(protocol)
                tried.append(estimate.boxes_tried)
    for name, q in queries.items():
        height, width = q.images.shape[1:3]
        for i in range(len(q.images)):
            if rng.random() >= background_per_image:
                continue
            box = background_box((width, height), q.boxes_obj[i], tuple(q.boxes_obj[i][2:]), rng)
            if box is None:
                continue
            estimate = engine.estimate(q.images[i], bbox=box, K=q.K)
            evidence.append(estimate.best.evidence)
            right.append(False)
            group.append(name)
            kind.append("background")
            tried.append(estimate.boxes_tried)
    return Samples(np.array(evidence), np.array(right), np.array(group), np.array(kind),
                   np.full(len(right), distance), np.array(tried, np.int64))


def default_model_and_spec(model_dir: Path) -> tuple[Settings, Any, TemplateSpec]:
    """The settings, the feature model of ``model_dir`` and the default template set the calibrations register
    their objects with."""
    from service.inference.onnx_model import FeatureModel

    settings = Settings()
    model = FeatureModel.load(model_dir, intra_threads=settings.ort_intra_threads,
                              inter_threads=settings.ort_inter_threads)
    spec = TemplateSpec(views=settings.views, inplane_step_deg=settings.inplane_step_deg,
                        render_size=settings.render_size, crop_margin=settings.crop_margin)
    return settings, model, spec


def object_groups(training_groups: int, seed: int = 0) -> list[list]:
    """The validation objects, then ``training_groups`` groups of ``GROUP_SIZE`` training-split objects
    (drawn at random, no symmetric ones): each group is registered on its own, like one deployment."""
    train, val = split_sources(GROUP_SIZE)
    pool = [s for s in train if s.name not in SYMMETRIC_TRAINING_OBJECTS]
    picks = np.random.default_rng(seed).choice(len(pool), training_groups * GROUP_SIZE, replace=False)
    return [val] + [[pool[i] for i in picks[g * GROUP_SIZE:(g + 1) * GROUP_SIZE]] for g in range(training_groups)]


def concatenate(parts: list[Samples]) -> Samples:
    return Samples(*(np.concatenate([getattr(p, name) for p in parts]) for name in SAMPLE_FIELDS))


def fit_hidden_layer(x: np.ndarray, y: np.ndarray, units: int = HIDDEN_UNITS, seeds: int = HIDDEN_SEEDS,
                     weight_decay: float = WEIGHT_DECAY, steps: int = ADAM_STEPS,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``seeds`` logistic models through ``units`` tanh units each, fitted to standardised ``x`` by full-batch
    Adam on the mean log loss plus ``weight_decay`` × the squared weights (not the biases), from seeded starts.

    Returns the average of their logits as one layer: (hidden weights (d, units × seeds), hidden bias, output
    weights, output bias)."""
    n, d = x.shape
    rngs = [np.random.default_rng(seed) for seed in range(seeds)]
    starts = [(rng.normal(0.0, 1.0 / np.sqrt(d), (d, units)), rng.normal(0.0, 1.0 / np.sqrt(units), units))
              for rng in rngs]
    # the nets are independent: fitted side by side, a leading axis each (Adam's steps are per parameter)
    params = [np.stack([w for w, _ in starts]), np.zeros((seeds, units)), np.stack([w for _, w in starts]),
              np.zeros(seeds)]
    first = [np.zeros_like(p) for p in params]
    second = [np.zeros_like(p) for p in params]
    for step in range(1, steps + 1):
        hidden_w, hidden_b, out_w, out_b = params
        hidden = np.tanh(x @ hidden_w + hidden_b[:, None, :])  # (seeds, n, units)
        p = 1.0 / (1.0 + np.exp(-((hidden @ out_w[:, :, None])[..., 0] + out_b[:, None])))
        error = (p - y) / n  # d(mean log loss) / d(logit), per net
        back = error[:, :, None] * out_w[:, None, :] * (1.0 - hidden ** 2)
        grads = [x.T @ back + weight_decay * hidden_w, back.sum(axis=1),
                 (error[:, None, :] @ hidden)[:, 0] + weight_decay * out_w, error.sum(axis=1)]
        for k, grad in enumerate(grads):
            first[k] = 0.9 * first[k] + 0.1 * grad
            second[k] = 0.999 * second[k] + 0.001 * grad ** 2
            params[k] = params[k] - ADAM_RATE * (first[k] / (1 - 0.9 ** step)) / (
                np.sqrt(second[k] / (1 - 0.999 ** step)) + 1e-8)
    hidden_w, hidden_b, out_w, out_b = params
    return (np.concatenate(list(hidden_w), axis=1), hidden_b.reshape(-1), out_w.reshape(-1) / seeds,
            float(out_b.mean()))


def fit_calibrator(samples: Samples, features: tuple[str, ...] = DEFAULT_FEATURES, l2: float = L2,
                   hidden_units: int = 0) -> Calibrator:
    """A calibrator of ``features`` fitted on ``samples``: logistic (ridge ``l2``) with ``hidden_units`` 0,
    otherwise through a hidden layer of that many units a net (``fit_hidden_layer``)."""
    columns = [EVIDENCE.index(f) for f in features]
    x = samples.evidence[:, columns]
    mean, scale = standardisation(x)
    y = samples.right.astype(np.float64)
    if hidden_units:
        hidden_w, hidden_b, weights, bias = fit_hidden_layer((x - mean) / scale, y, hidden_units)
        return Calibrator(tuple(features), mean, scale, weights, bias, hidden_w, hidden_b)
    weights, bias = fit_logistic((x - mean) / scale, y, l2)
    return Calibrator(tuple(features), mean, scale, weights, bias)


def held_out_probabilities(samples: Samples, features: tuple[str, ...] = DEFAULT_FEATURES,
                           hidden_units: int = 0) -> np.ndarray:
    """Each sample's probability from a calibrator fitted without its object (leave-one-object-out)."""
    out = np.empty(len(samples.right))
    for name in np.unique(samples.group):
        held = samples.group == name
        out[held] = fit_calibrator(samples.subset(~held), features, hidden_units=hidden_units).probability(
            samples.evidence[held])
    return out


def summary(probabilities: np.ndarray, samples: Samples, thresholds=(0.5, 0.7, 0.8)) -> dict:
    """AUROC, ECE, mean confidence against accuracy and kept coverage/accuracy per protocol; background
    acceptance per threshold. With samples from more than one distance range, each range is also summarised
    on its own (``by_distance``): a calibration that holds on near objects can be off on small ones. Where the
    samples record the box search, the answers of the first box and those the search picked among more are
    summarised apart too (``by_search``, background boxes included in each)."""
    out: dict = {}
    for kind in CALIBRATION_PROTOCOLS:
        inside = samples.kind == kind
        if not inside.any():
            continue
        p, y = probabilities[inside], samples.right[inside]
        out[kind] = {"answers": int(inside.sum()), "acc15": round(100 * float(y.mean()), 1),
                     "mean_confidence": round(100 * float(p.mean()), 1),
                     "auroc": round(auroc(p, y), 3), "ece": round(expected_calibration_error(p, y), 3),
                     "auroc_score": round(auroc(samples.evidence[inside, 0], y), 3),
                     "kept": [kept_at_threshold(p, y, t) for t in thresholds]}
    background = samples.kind == "background"
    if background.any():
        out["background"] = {"boxes": int(background.sum()),
                             "accepted_pct": {str(t): round(100 * float((probabilities[background] >= t).mean()), 1)
                                              for t in thresholds}}
    ranges = np.unique(samples.distance)
    if len(ranges) > 1:
        out["by_distance"] = {str(name): summary(probabilities[samples.distance == name],
                                                 samples.subset(samples.distance == name), thresholds)
                              for name in ranges}
    if (samples.boxes_tried > 0).all() and (samples.boxes_tried > 1).any() and (samples.boxes_tried == 1).any():
        searched = samples.boxes_tried > 1
        out["by_search"] = {name: summary(probabilities[keep], samples.subset(keep), thresholds)
                            for name, keep in (("first_box", ~searched), ("searched", searched)) if keep.any()}
    return out


def write_manifest_block(model_dir: Path, calibrator: Calibrator | DetectionCalibrator, provenance: dict, block: str = "confidence") -> None:
    """Store the calibration as ``block`` of ``model_dir/manifest.json`` (the graphs and their hash are
    untouched)."""
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest[block] = {**calibrator.to_manifest(), "fitted_on": provenance}
    path.write_text(json.dumps(manifest, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--queries", type=int, default=100, help="queries per validation object")
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--training-groups", type=int, default=2,
                        help=f"groups of {GROUP_SIZE} training-split objects added to the validation objects")
    parser.add_argument("--features", default=",".join(DEFAULT_FEATURES))
    parser.add_argument("--hidden-units", type=int, default=HIDDEN_UNITS,
                        help=f"tanh units of each of the {HIDDEN_SEEDS} averaged nets; 0: a linear logistic model")
    parser.add_argument("--write", action="store_true", help="fit on every sample and write the manifest block")
    parser.add_argument("--block", default="confidence", choices=("confidence", "confidence_without_pairs"),
                        help="the manifest block written: confidence_without_pairs is the engine's calibration for "
                             "banks without cell points (format 2), fitted without the pair evidence")
    parser.add_argument("--samples-out", type=Path, default=None, help="save the collected samples (.npz)")
    parser.add_argument("--samples-in", type=Path, nargs="+", default=None,
                        help="fit on samples saved by --samples-out (one file or several, pooled) instead of "
                             "collecting them again")
    parser.add_argument("--distances", default="default",
                        help="camera distance ranges the queries are rendered at, comma-separated names of "
                             f"synthetic_eval.DISTANCE_RANGES ({', '.join(sorted(DISTANCE_RANGES))}): each range "
                             "gives every object its own set of queries")
    parser.add_argument("--occlusion", choices=sorted(OCCLUSION_LEVELS), default="default",
                        help="how the query images are occluded (synthetic_eval.OCCLUSION_LEVELS); to fit on "
                             "several levels, save each one's samples and pool them with --samples-in")
    parser.add_argument("--current", action="store_true",
                        help="also summarise the model's stored calibration (the --block read from the manifest) "
                             "on these samples")
    args = parser.parse_args(argv)
    distances = args.distances.split(",")
    unknown = sorted(set(distances) - set(DISTANCE_RANGES))
    if unknown:
        parser.error(f"unknown distance range(s) {unknown}; known: {sorted(DISTANCE_RANGES)}")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from service.pipeline import PoseEngine

    settings, model, spec = default_model_and_spec(args.model)
    groups = object_groups(args.training_groups)
    provenance: dict = {"queries_per_object": args.queries, "distances": distances, "occlusion": args.occlusion,
                        "objects": [[s.name for s in group] for group in groups]}
    if args.samples_in:
        parts, provenances = [], []
        for path in args.samples_in:
            with np.load(path) as saved:
                parts.append(Samples(**{name: saved[name] for name in SAMPLE_FIELDS if name in saved}))
                if "provenance" in saved:  # what the samples were collected from, not this command's flags
                    provenances.append(json.loads(str(saved["provenance"])))
            if parts[-1].evidence.shape[1] != len(EVIDENCE):
                parser.error(f"{path} holds {parts[-1].evidence.shape[1]} kinds of evidence, the engine "
                             f"reads {len(EVIDENCE)}: collect them again")
        samples = concatenate(parts)
        if provenances:
            provenance = provenances[0] if len(provenances) == 1 else {"pooled": provenances}
    else:
        parts = []
        for distance in distances:
            for group in groups:
                engine = PoseEngine(model, settings)
                queries = prepare(engine, args.queries, args.cache_dir, spec, backend=settings.render_backend,
                                  sources=group, distances=DISTANCE_RANGES[distance],
                                  occlusion=OCCLUSION_LEVELS[args.occlusion])
                parts.append(collect(engine, queries, distance=distance))
        samples = concatenate(parts)
    if args.samples_out:
        np.savez(args.samples_out, **samples.__dict__, provenance=np.array(json.dumps(provenance)))
    features = tuple(args.features.split(","))
    if args.current:
        stored = Calibrator.from_manifest(json.loads((args.model / "manifest.json").read_text()).get(args.block))
        if stored is None:
            parser.error(f"{args.model} has no {args.block} block to summarise")
        print(json.dumps({f"stored_{args.block}": summary(stored.probability(samples.evidence), samples)}, indent=1))
    held_out = held_out_probabilities(samples, features, args.hidden_units)
    print(json.dumps({"leave_one_object_out": summary(held_out, samples)}, indent=1))
    if args.write:
        calibrator = fit_calibrator(samples, features, hidden_units=args.hidden_units)
        # samples saved before --occlusion existed were rendered at the default level
        parts_provenance = provenance.get("pooled", [provenance])
        occlusion = sorted({part.get("occlusion", "default") for part in parts_provenance})
        answered = [kind for kind in CALIBRATION_PROTOCOLS if kind in samples.kind]
        print(json.dumps({"in_sample": summary(calibrator.probability(samples.evidence), samples)}, indent=1))
        write_manifest_block(args.model, calibrator, {
            "data": "model_export.synthetic_eval renders of the split's validation objects and of groups of "
                    f"training objects, protocols {', '.join(answered)} and background boxes, camera "
                    f"distance ranges {', '.join(str(d) for d in np.unique(samples.distance))}, occlusion "
                    f"{', '.join(occlusion)}",
            **provenance, "samples": len(samples.right),
            "model": (f"{args.hidden_units} tanh units × {HIDDEN_SEEDS} nets averaged, weight decay {WEIGHT_DECAY:g}"
                      if args.hidden_units else f"linear, ridge {L2:g}")}, args.block)
        print(f"wrote the {args.block} block of {args.model / 'manifest.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
