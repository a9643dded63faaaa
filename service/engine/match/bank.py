"""Template banks: per-object descriptors, masks and poses, stored as one ``.npz`` (no pickle), atomically.

A bank is built dense (``TemplateBank``: every grid location of every template, float16) and stored, since
format 2, the way the engine serves it (``CompactBank``): only the masked locations' descriptors, as int8
unit rows with one scale each (``matching.MaskedDescriptors``), plus the two small per-object bases the
pre-stages project on. The pre-stages' pooled vectors are re-derived from those rows when a bank is loaded
(``matching.prepare_masked``), not stored. Format 3 adds each masked row's object-frame point
(``cell_points``, for the pose from correspondences); a format 2 bank has none and is served with the templates'
pose only. The zip members are stored uncompressed, so the masked rows can be memory-mapped straight
from the file (``load_bank(..., mmap=True)``): a process then holds in its own memory only the pre-stages, and
reads the rows of the templates a query scores exactly from the page cache.

Format 1 banks (dense float16, written before) still load: they are converted on load (the slow path:
the bases are fitted again, as when a bank is built) and served the same; re-registering the object, or
saving the loaded bank again, writes the current format (a converted bank still has no cell points).

A bank is tied to the feature model that embedded it by the model's content hash; loading a bank made
by another model is refused (``BankMismatch``) so stale descriptors are never matched.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.atomic import atomic_write
from service.engine.checks import check_shape
from service.engine.match.mapped import map_region
from service.engine.match.matching import FINE_STAGE, MaskedDescriptors, PreparedBank, prepare_bank, prepare_masked
from service.errors import BankMismatch, InvalidInput

BANK_FORMAT_VERSION = 3
DENSE_FORMAT_VERSION = 1  # still read, converted on load
READABLE_COMPACT_VERSIONS = (2, BANK_FORMAT_VERSION)  # 2: as 3 without cell points
_POSES = ("R_m2c", "view_index", "inplane_deg", "boxes")
_DENSE_ARRAYS = ("descriptors", "masks", *_POSES)
_COMPACT_ARRAYS = ("codes", "row_scales", "locations", "offsets", "basis", "coarse_basis", *_POSES)


@dataclass
class TemplateBank:
    """One object's templates, dense (what a build produces).

    Attributes:
        descriptors: (N, H, W, D) float16, L2-normalised per location.
        masks: (N, H, W) bool matching masks at the descriptor grid.
        R_m2c: (N, 3, 3) float64 object→camera rotation shown by each template (OpenCV axes).
        view_index: (N,) int32 viewpoint each template was rendered from.
        inplane_deg: (N,) float32 image rotation (counter-clockwise) applied to that view.
        boxes: (N, 4) float32 silhouette box [x, y, w, h] in the (rotated) render, pixels.
        meta: JSON-able facts: model_hash, model_name, focal_px, distance_mm, render_size, views,
            inplane_step_deg, crop_margin, diameter_mm, object name.
        points: (N, H, W, 3) float16 object-frame point (mm) each cell centre shows, NaN where the cell has no
            depth (``correspondence.lift_cells``); None for a bank built without them.
    """

    descriptors: np.ndarray
    masks: np.ndarray
    R_m2c: np.ndarray
    view_index: np.ndarray
    inplane_deg: np.ndarray
    boxes: np.ndarray
    meta: dict = field(default_factory=dict)
    points: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.descriptors)
        check_shape(self.descriptors, (n, "H", "W", "D"), "descriptors")
        check_shape(self.masks, (n, self.descriptors.shape[1], self.descriptors.shape[2]), "masks")
        _check_poses(self, n)
        if self.points is not None:
            check_shape(self.points, (*self.masks.shape, 3), "points")

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def model_hash(self) -> str:
        return str(self.meta.get("model_hash", ""))

    @property
    def grid(self) -> tuple[int, int]:
        return int(self.descriptors.shape[1]), int(self.descriptors.shape[2])


@dataclass
class CompactBank:
    """One object's templates in their served form, with the pre-stages prepared (what formats 2 and 3 store,
    plus the pooled vectors re-derived from it).

    Attributes:
        prepared: the masked int8 rows and every pre-stage array (``matching.PreparedBank``).
        grid: (H, W) the descriptor grid. R_m2c, view_index, inplane_deg, boxes, meta: as ``TemplateBank``'s.
        cell_points: (K, 3) float16, the object-frame point of each masked row's cell (``TemplateBank.points``
            at the masks, in the rows' order); None for a bank built without them (its answers keep the templates' pose).
    """

    prepared: PreparedBank
    grid: tuple[int, int]
    R_m2c: np.ndarray
    view_index: np.ndarray
    inplane_deg: np.ndarray
    boxes: np.ndarray
    meta: dict = field(default_factory=dict)
    cell_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        # the dtypes the file stores, so that a bank served from memory and one loaded from disk agree
        self.R_m2c = np.asarray(self.R_m2c, np.float64)
        self.view_index = np.asarray(self.view_index, np.int32)
        self.inplane_deg = np.asarray(self.inplane_deg, np.float32)
        self.boxes = np.asarray(self.boxes, np.float32)
        _check_poses(self, len(self.prepared.masked))
        if self.prepared.masked.dense_shape[0] != self.grid[0] * self.grid[1]:
            raise InvalidInput(f"masked rows on {self.prepared.masked.dense_shape[0]} locations, grid {self.grid}")
        if self.cell_points is not None:
            self.cell_points = np.asarray(self.cell_points, np.float16)
            check_shape(self.cell_points, (len(self.prepared.masked.scales), 3), "cell_points")

    def __len__(self) -> int:
        return len(self.prepared.masked)

    @property
    def model_hash(self) -> str:
        return str(self.meta.get("model_hash", ""))


def _check_poses(bank: TemplateBank | CompactBank, n: int) -> None:
    check_shape(bank.R_m2c, (n, 3, 3), "R_m2c")
    check_shape(bank.view_index, (n,), "view_index")
    check_shape(bank.inplane_deg, (n,), "inplane_deg")
    check_shape(bank.boxes, (n, 4), "boxes")


def compact_bank(bank: TemplateBank | CompactBank) -> CompactBank:
    """``bank`` in its served form (a ``CompactBank`` is returned as it is)."""
    if isinstance(bank, CompactBank):
        return bank
    points = None if bank.points is None else bank.points[bank.masks.astype(bool)]
    return CompactBank(prepare_bank(bank.descriptors, bank.masks), bank.grid, bank.R_m2c, bank.view_index,
                       bank.inplane_deg, bank.boxes, dict(bank.meta), points)


def save_bank(path: str | Path, bank: TemplateBank | CompactBank) -> None:
    """Write ``bank`` to ``path`` atomically in the current format (a dense bank is compacted first): a temp file in
    the same folder, then ``os.replace``. Uncompressed members, so that ``load_bank`` can memory-map them."""
    compact = compact_bank(bank)
    meta = dict(compact.meta, format_version=BANK_FORMAT_VERSION, grid=list(compact.grid))
    masked = compact.prepared.masked
    arrays = {
        "codes": masked.codes,
        "row_scales": masked.scales,
        "locations": masked.locations,
        "offsets": masked.offsets,
        "basis": compact.prepared.basis.astype(np.float32),
        "coarse_basis": compact.prepared.coarse_basis.astype(np.float32),
        "R_m2c": compact.R_m2c.astype(np.float64),
        "view_index": compact.view_index.astype(np.int32),
        "inplane_deg": compact.inplane_deg.astype(np.float32),
        "boxes": compact.boxes.astype(np.float32),
        "meta_json": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    }
    if compact.cell_points is not None:
        arrays["cell_points"] = compact.cell_points.astype(np.float16)
    atomic_write(path, lambda handle: np.savez(handle, **arrays))  # type: ignore[arg-type]  # numpy's stub


def _mapped_member(path: Path, archive: zipfile.ZipFile, name: str) -> np.ndarray | None:
    """Member ``name``.npy of the open ``archive`` as a copy-on-write memory map of ``path`` (writable to
    numpy, so the compiled kernels take it; nothing writes to it), or None where it cannot be mapped
    (a compressed member, a Fortran-ordered or object array). Its CRC is checked, as reading it would."""
    info = archive.getinfo(f"{name}.npy")
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, "rb") as handle:
        handle.seek(info.header_offset)
        local = handle.read(30)
        if local[:4] != b"PK\x03\x04":
            raise InvalidInput(f"{path}: member {name} has no local header")
        member_start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + \
            int.from_bytes(local[28:30], "little")
        handle.seek(member_start)
        version = np.lib.format.read_magic(handle)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(handle)
        start = handle.tell()
        handle.seek(member_start)
        npy_header = handle.read(start - member_start)
    if fortran or dtype.hasobject or not shape or 0 in shape:
        return None
    if start + int(np.prod(shape)) * dtype.itemsize > path.stat().st_size:
        raise InvalidInput(f"{path}: member {name} is truncated")
    mapped = map_region(path, start, dtype, shape)
    if zlib.crc32(mapped.data, zlib.crc32(npy_header)) != info.CRC:
        raise InvalidInput(f"{path}: member {name} is corrupt (CRC mismatch)")
    return mapped


def _mapped_or_read(path: Path, name: str) -> np.ndarray:
    """Member ``name`` of the bank file memory-mapped (``_mapped_member``), or read where it cannot be mapped."""
    with zipfile.ZipFile(path) as archive:
        mapped = _mapped_member(path, archive, name)
    if mapped is not None:
        return mapped
    with np.load(path, allow_pickle=False) as data:
        return data[name]


def load_bank(path: str | Path, expected_model_hash: str | None = None, mmap: bool = False) -> CompactBank:
    """Read a bank (format 3 or 2, or a format 1 one converted) with its pre-stages prepared; with
    ``expected_model_hash`` refuse one embedded by another model. ``mmap`` maps the masked rows (and
    the cell points) from the file instead of reading them into memory (formats 2 and 3).

    Raises:
        BankMismatch: the bank's model hash differs (rebuild the bank with the loaded model).
        InvalidInput: the file is not a posebank bank, or of a format this version does not read.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta_json"]).decode())
            version = meta.get("format_version")
            if version not in (DENSE_FORMAT_VERSION, *READABLE_COMPACT_VERSIONS):
                raise InvalidInput(f"{path}: bank format {version} is not readable by this version (it reads "
                                   f"{DENSE_FORMAT_VERSION}, {READABLE_COMPACT_VERSIONS}); re-register the object")
            _check_model(path, meta, expected_model_hash)
            if version == DENSE_FORMAT_VERSION:
                dense = TemplateBank(meta=meta, **{name: data[name] for name in _DENSE_ARRAYS})
                return compact_bank(dense)
            arrays = {name: data[name] for name in _COMPACT_ARRAYS if not (mmap and name == "codes")}
            has_points = "cell_points" in data.files  # optional member (format 3)
            cell_points = data["cell_points"] if has_points and not mmap else None
        if mmap:
            arrays["codes"] = _mapped_or_read(path, "codes")
            cell_points = _mapped_or_read(path, "cell_points") if has_points else None
    except InvalidInput:
        raise
    except BankMismatch:
        raise
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInput(f"{path} is not a readable template bank: {exc}") from exc
    grid = (int(meta["grid"][0]), int(meta["grid"][1]))
    masked = MaskedDescriptors(arrays["codes"], arrays["row_scales"], arrays["locations"], arrays["offsets"],
                               (grid[0] * grid[1], int(arrays["basis"].shape[0])))
    if arrays["basis"].shape[1] != min(FINE_STAGE.dim, masked.dense_shape[1]):
        raise InvalidInput(f"{path}: basis of {arrays['basis'].shape[1]} directions, expected "
                           f"{min(FINE_STAGE.dim, masked.dense_shape[1])}")
    prepared = prepare_masked(masked, arrays["basis"], grid, arrays["coarse_basis"])
    return CompactBank(prepared, grid, meta=meta, cell_points=cell_points,
                       **{name: arrays[name] for name in _POSES})


def _check_model(path: Path, meta: dict, expected_model_hash: str | None) -> None:
    if expected_model_hash is not None and meta.get("model_hash") != expected_model_hash:
        raise BankMismatch(
            f"bank {path} was built with model {meta.get('model_name')!r} (hash {str(meta.get('model_hash'))[:12]}), "
            f"but the loaded model has hash {expected_model_hash[:12]}; rebuild it (re-register the object)"
        )
