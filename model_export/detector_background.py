"""Write a model's detector background cells: the descriptors of background images, which every object's cell
head (``service/engine/detect/heads.py``) is fitted against as "not the object".

The crops are random squares (60–300 px of a 480 px background, the range of object sizes the detector
searches) of ``data_queries.BackgroundSource`` (procedural textures and the sample images other packages ship;
never evaluation data), photometrically jittered like the training queries, embedded by the model itself.
Stored as int8 unit rows × 127 in ``detector_background.npy`` beside the graphs (not part of the model hash:
the descriptors do not change). Usage::

    python -m model_export.detector_background --model models/default [--crops 160] [--seed 0]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from model_export.data_queries import BackgroundSource, photometric_jitter
from service.config import Settings
from service.engine.detect.heads import BACKGROUND_FILE
from service.engine.geometry.crop import square_crop

BACKGROUND_SIZE = 480
CROP_SIDES = (60.0, 300.0)


def background_crops(count: int, size: int, seed: int = 0) -> np.ndarray:
    """(count, size, size, 3) uint8 jittered random crops of random backgrounds; deterministic for a seed."""
    rng = np.random.default_rng(seed)
    source = BackgroundSource()
    crops = []
    for _ in range(count):
        image = photometric_jitter(source.sample(BACKGROUND_SIZE, rng), rng)
        side = rng.uniform(*CROP_SIDES)
        x, y = rng.uniform(0, BACKGROUND_SIZE - side, 2)
        crops.append(square_crop(image, np.array([x, y, side, side]), size, 1.0)[0])
    return np.stack(crops)


def background_cells(model, count: int, seed: int = 0) -> np.ndarray:
    """(count · cells, D) int8 unit rows × 127 of ``count`` background crops embedded by ``model``."""
    descriptors = model.embed(background_crops(count, model.input_size, seed))
    cells = descriptors.reshape(-1, descriptors.shape[-1])
    return np.clip(np.round(cells * 127), -127, 127).astype(np.int8)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--crops", type=int, default=160)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from service.inference.onnx_model import FeatureModel

    model = FeatureModel.load(args.model)
    cells = background_cells(model, args.crops, args.seed)
    np.save(Path(args.model) / BACKGROUND_FILE, cells, allow_pickle=False)
    print(f"wrote {len(cells)} background cells ({cells.nbytes / 1e6:.1f} MB) to {Path(args.model) / BACKGROUND_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
