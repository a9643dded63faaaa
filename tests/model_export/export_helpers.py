"""Helpers shared by the model_export tests (a uniquely named module: every conftest.py is imported as
``conftest``, so tests must not import from it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

REPO_ROOT = Path(__file__).resolve().parents[2]
# Read-only shared data, referenced in place (never copied into the repo).
DEMO_DIR = REPO_ROOT / ".." / "shared" / "data" / "template_pose_demo"
DEMO_IMAGES = sorted(DEMO_DIR.glob("*/query_*.png"))


def real_crops(count: int, size: int, seed: int = 0) -> np.ndarray:
    """count RGB uint8 crops (count, size, size, 3) from the demo queries: random sub-squares of 60-100 % side,
    resized to size, so a batch holds different images."""
    from PIL import Image

    assert DEMO_IMAGES, f"no demo images under {DEMO_DIR}"
    rng = np.random.default_rng(seed)
    crops = []
    for index in range(count):
        image = Image.open(DEMO_IMAGES[index % len(DEMO_IMAGES)]).convert("RGB")
        side = int(min(image.size) * rng.uniform(0.6, 1.0))
        x0 = int(rng.integers(0, image.size[0] - side + 1))
        y0 = int(rng.integers(0, image.size[1] - side + 1))
        crop = image.crop((x0, y0, x0 + side, y0 + side)).resize((size, size), Image.BILINEAR)
        crops.append(np.asarray(crop))
    return np.stack(crops)


def normalise(rgb: np.ndarray, normalization: dict) -> np.ndarray:
    """(N, S, S, 3) uint8 → (N, 3, S, S) float32, exactly as the serving engine does it."""
    mean = np.asarray(normalization["mean"], dtype=np.float32)
    std = np.asarray(normalization["std"], dtype=np.float32)
    x = (rgb.astype(np.float32) / 255.0 - mean) / std
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32)


class OrtChain:
    """Runs a model folder's graphs in order with ONNX Runtime only, feeding inputs by name (engine contract)."""

    def __init__(self, model_dir: Path, threads: int = 2, optimise: bool = True):
        """optimise=False keeps a QDQ graph unfused: ONNX Runtime then dequantises every quantised tensor and runs
        float kernels, which computes the quantised model's exact arithmetic with no integer kernel involved."""
        self.manifest = json.loads((model_dir / "manifest.json").read_text())
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        if not optimise:
            options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        self.sessions = [ort.InferenceSession(str(model_dir / g), options, providers=["CPUExecutionProvider"])
                         for g in self.manifest["graphs"]]

    def run(self, image: np.ndarray) -> dict[str, np.ndarray]:
        values = {self.manifest["input_name"]: image}
        for session in self.sessions:
            outputs = session.run(None, {i.name: values[i.name] for i in session.get_inputs()})
            values.update({o.name: v for o, v in zip(session.get_outputs(), outputs)})
        return values


def assert_close(actual: np.ndarray, expected: np.ndarray, rel: float = 1e-4, what: str = "") -> None:
    """Norm-relative error <= rel, and max-abs error <= 10·rel·max|expected| (a sensible per-element bound)."""
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    assert np.isfinite(actual).all(), f"{what}: non-finite values"
    scale = np.linalg.norm(expected)
    assert scale > 0, f"{what}: reference is all zeros, the comparison would prove nothing"
    relative = np.linalg.norm(actual - expected) / scale
    max_abs = np.abs(actual - expected).max()
    bound = 10 * rel * np.abs(expected).max()
    assert relative <= rel, f"{what}: ||a-b||/||b|| = {relative:.3g} > {rel}"
    assert max_abs <= bound, f"{what}: max |a-b| = {max_abs:.3g} > {bound:.3g}"
