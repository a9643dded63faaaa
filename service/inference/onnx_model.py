"""Feature models on ONNX Runtime: a folder with ``manifest.json`` and one or more chained ONNX graphs.

The manifest (written by ``model_export``) names the graphs in order (``graphs``; or a single ``onnx``).
The first graph takes ``input_name`` (B, 3, S, S) float32; each later graph's inputs are fed by name from
the outputs seen so far; ``output_name`` is (B, D, H, W). Normalisation happens here, in numpy:
``x = (rgb / 255 - mean) / std``. Descriptors leave L2-normalised per location as (B, H, W, D).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.engine.checks import check_shape
from service.engine.match.matching import l2_normalise
from service.errors import ModelError
from service.inference.providers import CPU, resolve_providers

logger = logging.getLogger(__name__)

REQUIRED_KEYS = ("input_size", "normalization", "grid", "descriptor_dim", "hash")


def hash_files(paths: list[Path]) -> str:
    """sha256 over the bytes of ``paths`` in order (how model_export computes the manifest hash)."""
    digest = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def describe_model_dir(model_dir: Path) -> str:
    """One line for the CLIs that write a model folder: its files with sizes, and its hash."""
    manifest = json.loads((Path(model_dir) / "manifest.json").read_text())
    sizes = ", ".join(f"{f} {(Path(model_dir) / f).stat().st_size / 1e6:.1f} MB" for f in manifest["files"])
    return f"wrote {model_dir} ({sizes}); hash {manifest['hash']}"


def _graph_files(model_dir: Path, manifest: dict) -> list[Path]:
    names = manifest.get("graphs") or ([manifest["onnx"]] if "onnx" in manifest else [])
    if not names:
        raise ModelError(f"{model_dir}/manifest.json lists no ONNX graph ('graphs' or 'onnx')")
    files = []
    for name in names:
        path = (model_dir / name).resolve()
        if model_dir.resolve() not in path.parents or not path.is_file():
            raise ModelError(f"{model_dir}: graph {name!r} named by the manifest is missing")
        files.append(path)
    extra = [model_dir / n for n in manifest.get("external_data", [])]
    return files + extra


@dataclass
class FeatureModel:
    """An image → descriptor-grid model run by ONNX Runtime (no torch)."""

    model_dir: Path
    manifest: dict
    sessions: list

    @classmethod
    def load(cls, model_dir: str | Path, intra_threads: int = 2, inter_threads: int = 1,
             verify_hash: bool = True, providers: list[str] | None = None,
             providers_required: bool = False) -> FeatureModel:
        """Open the manifest and graphs; raises ModelError with what is wrong and where.

        ``providers``: ONNX Runtime execution providers in order of preference (None: CPU); those not installed
        are dropped with a warning, or, with ``providers_required``, refused (``providers.resolve_providers``)."""
        import onnxruntime as ort

        model_dir = Path(model_dir)
        manifest_path = model_dir / "manifest.json"
        if not manifest_path.is_file():
            raise ModelError(f"no feature model at {model_dir}: {manifest_path} is missing "
                             f"(export one with 'posebank export' or set POSEBANK_MODEL)")
        try:
            manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise ModelError(f"{manifest_path} is not valid JSON: {exc}") from exc
        missing = [k for k in REQUIRED_KEYS if k not in manifest]
        if missing:
            raise ModelError(f"{manifest_path} lacks {missing}")
        files = _graph_files(model_dir, manifest)
        if verify_hash:
            actual = hash_files(files)
            if actual != manifest["hash"]:
                raise ModelError(f"{model_dir}: graph files hash {actual[:12]} but the manifest says "
                                 f"{manifest['hash'][:12]}; the folder was modified or is incomplete")
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_threads
        options.inter_op_num_threads = inter_threads
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Spinning intra-op threads keep burning the cores after each run and starve the numpy matching
        # that follows in the same request (benchmarks/load_test.py shows it in the /pose latency).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        graph_count = len(manifest.get("graphs") or [manifest.get("onnx")])
        available = list(ort.get_available_providers())
        choice = resolve_providers(providers or [CPU], available, providers_required)
        if (message := choice.message(available)) is not None:
            logger.warning(message)
        try:
            sessions = [ort.InferenceSession(str(f), options, providers=choice.providers)
                        for f in files[:graph_count]]
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ModelError(f"{model_dir}: ONNX Runtime cannot load the graphs: {exc}") from exc
        model = cls(model_dir, manifest, sessions)
        logger.info("loaded feature model %s (%s) from %s", model.name, model.hash[:12], model_dir)
        return model

    @property
    def providers(self) -> list[str]:
        """The execution providers the sessions run on, in ONNX Runtime's order of preference."""
        return list(self.sessions[0].get_providers())

    @property
    def name(self) -> str:
        return str(self.manifest.get("name", self.model_dir.name))

    @property
    def hash(self) -> str:
        return str(self.manifest["hash"])

    @property
    def input_size(self) -> int:
        return int(self.manifest["input_size"])

    @property
    def grid(self) -> tuple[int, int]:
        height, width = self.manifest["grid"]
        return int(height), int(width)

    @property
    def descriptor_dim(self) -> int:
        return int(self.manifest["descriptor_dim"])

    def preprocess(self, images: np.ndarray) -> np.ndarray:
        """(N, S, S, 3) uint8 RGB → (N, 3, S, S) float32 normalised, C-contiguous.

        One strided copy into the NCHW array, then in place: the same values as
        ``(images / 255 - mean) / std`` in float32, without the temporaries or the copy ONNX Runtime makes of a
        transposed input."""
        size = self.input_size
        check_shape(images, ("N", size, size, 3), "images")
        norm = self.manifest["normalization"]
        mean = np.asarray(norm["mean"], np.float32).reshape(1, 3, 1, 1)
        std = np.asarray(norm["std"], np.float32).reshape(1, 3, 1, 1)
        x = np.empty((len(images), 3, size, size), np.float32)
        np.copyto(x, images.transpose(0, 3, 1, 2))
        x /= np.float32(255.0)
        x -= mean
        x /= std
        return x

    def run(self, batch: np.ndarray) -> np.ndarray:
        """Normalised (B, 3, S, S) → raw (B, D, H, W) from the chained graphs."""
        feeds = {self.manifest.get("input_name", "image"): batch}
        for session in self.sessions:
            inputs = {i.name: feeds[i.name] for i in session.get_inputs()}
            names = [o.name for o in session.get_outputs()]
            feeds.update(zip(names, session.run(names, inputs)))
        return feeds[self.manifest.get("output_name", "descriptors")]

    def embed(self, images: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """(N, S, S, 3) uint8 RGB crops → (N, H, W, D) float32 descriptors, L2-normalised per location."""
        if len(images) == 0:
            height, width = self.grid
            return np.zeros((0, height, width, self.descriptor_dim), np.float32)
        out = []
        for start in range(0, len(images), batch_size):
            raw = self.run(self.preprocess(images[start : start + batch_size]))
            out.append(l2_normalise(raw.transpose(0, 2, 3, 1)))
        return np.concatenate(out).astype(np.float32, copy=False)
