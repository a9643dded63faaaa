"""Template banks: per-object descriptors, masks and poses, stored as one ``.npz`` (no pickle), atomically.

A bank is tied to the feature model that embedded it by the model's content hash; loading a bank made
by another model is refused (``BankMismatch``) so stale descriptors are never matched.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.atomic import atomic_write
from service.engine.checks import check_shape
from service.errors import BankMismatch, InvalidInput

BANK_FORMAT_VERSION = 1
_ARRAYS = ("descriptors", "masks", "R_m2c", "view_index", "inplane_deg", "boxes")


@dataclass
class TemplateBank:
    """One object's templates.

    Attributes:
        descriptors: (N, H, W, D) float16, L2-normalised per location.
        masks: (N, H, W) bool matching masks at the descriptor grid.
        R_m2c: (N, 3, 3) float64 object→camera rotation shown by each template (OpenCV axes).
        view_index: (N,) int32 viewpoint each template was rendered from.
        inplane_deg: (N,) float32 image rotation (counter-clockwise) applied to that view.
        boxes: (N, 4) float32 silhouette box [x, y, w, h] in the (rotated) render, pixels.
        meta: JSON-able facts: model_hash, model_name, focal_px, distance_mm, render_size, views,
            inplane_step_deg, crop_margin, diameter_mm, object name.
    """

    descriptors: np.ndarray
    masks: np.ndarray
    R_m2c: np.ndarray
    view_index: np.ndarray
    inplane_deg: np.ndarray
    boxes: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.descriptors)
        check_shape(self.descriptors, (n, "H", "W", "D"), "descriptors")
        check_shape(self.masks, (n, self.descriptors.shape[1], self.descriptors.shape[2]), "masks")
        check_shape(self.R_m2c, (n, 3, 3), "R_m2c")
        check_shape(self.view_index, (n,), "view_index")
        check_shape(self.inplane_deg, (n,), "inplane_deg")
        check_shape(self.boxes, (n, 4), "boxes")

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def model_hash(self) -> str:
        return str(self.meta.get("model_hash", ""))


def save_bank(path: str | Path, bank: TemplateBank) -> None:
    """Write ``bank`` to ``path`` atomically: a temp file in the same folder, then ``os.replace``."""
    meta = dict(bank.meta, format_version=BANK_FORMAT_VERSION)
    arrays = {
        "descriptors": bank.descriptors.astype(np.float16),
        "masks": bank.masks.astype(bool),
        "R_m2c": bank.R_m2c.astype(np.float64),
        "view_index": bank.view_index.astype(np.int32),
        "inplane_deg": bank.inplane_deg.astype(np.float32),
        "boxes": bank.boxes.astype(np.float32),
        "meta_json": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    }
    atomic_write(path, lambda handle: np.savez(handle, **arrays))  # type: ignore[arg-type]  # numpy's stub


def load_bank(path: str | Path, expected_model_hash: str | None = None) -> TemplateBank:
    """Read a bank; with ``expected_model_hash`` refuse one embedded by another model.

    Raises:
        BankMismatch: the bank's model hash differs (rebuild the bank with the loaded model).
        InvalidInput: the file is not a posebank bank.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta_json"]).decode())
            arrays = {name: data[name] for name in _ARRAYS}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInput(f"{path} is not a readable template bank: {exc}") from exc
    if meta.get("format_version") != BANK_FORMAT_VERSION:
        raise InvalidInput(f"{path}: bank format {meta.get('format_version')} != {BANK_FORMAT_VERSION}")
    if expected_model_hash is not None and meta.get("model_hash") != expected_model_hash:
        raise BankMismatch(
            f"bank {path} was built with model {meta.get('model_name')!r} (hash {str(meta.get('model_hash'))[:12]}), "
            f"but the loaded model has hash {expected_model_hash[:12]}; rebuild it (re-register the object)"
        )
    return TemplateBank(meta=meta, **arrays)
