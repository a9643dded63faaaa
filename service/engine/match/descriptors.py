"""Masked descriptors and the pooled vectors the matching cascade scores: principal directions, cell pooling,
the exact score and its numpy reference, the int8 rows a bank stores (``MaskedDescriptors``) and an object's
prepared bank (``PreparedBank``). The cascade itself: ``cascade.py``; the stacked index: ``index.py``."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from service.engine.checks import check_shape
from service.engine.match.kernels import add_rows_at, masked_cosine_scores
from service.engine.match.mapped import mapping_of, will_need_segments
from service.engine.match.quantised_gemv import ZERO_POINT, QuantisedRows, quantise_rows
from service.errors import InvalidInput

logger = logging.getLogger(__name__)

@dataclass(frozen=True)
class StageShape:
    """A pre-stage's pooling grid (cells × cells) and projected dimension."""

    cells: int
    dim: int


FINE_STAGE = StageShape(cells=7, dim=32)  # the pooled vectors both pre-stages score
COARSE_RANK = 96  # principal directions of an object's pooled template vectors that the coarse stage keeps
BASIS_SAMPLE = 20_000  # masked patch descriptors used to fit an object's principal directions


def l2_normalise(descriptors: np.ndarray, axis: int = -1, eps: float = 1e-6) -> np.ndarray:
    """Unit-length descriptors along ``axis`` (zero vectors stay zero)."""
    norm = np.linalg.norm(descriptors, axis=axis, keepdims=True)
    return descriptors / np.maximum(norm, eps)


def _cell_slices(size: int, cells: int) -> list[np.ndarray]:
    return np.array_split(np.arange(size), min(cells, size))


def pool_cells(x: np.ndarray, cells: int) -> np.ndarray:
    """Sum a (N, H, W, C) grid over ``cells`` × ``cells`` near-equal blocks → (N, cells, cells, C).

    A grid smaller than ``cells`` gets one cell per location along that side.
    """
    _, height, width, _ = x.shape
    rows, cols = _cell_slices(height, cells), _cell_slices(width, cells)
    row_sums = np.stack([x[:, r].sum(axis=1) for r in rows], axis=1)
    return np.stack([row_sums[:, :, c].sum(axis=2) for c in cols], axis=2)


def top_directions(vectors: np.ndarray, rank: int) -> np.ndarray:
    """(G, min(rank, N, G)) orthonormal directions of largest uncentred variance of (N, G) ``vectors``.

    Uncentred, because the pre-stages approximate dot products, not distances. Computed exactly, from the
    smaller of the two Gram matrices, so it is deterministic.
    """
    n, width = vectors.shape
    k = min(rank, n, width)
    vectors = vectors.astype(np.float32, copy=False)
    if n < width:  # few templates: the right singular vectors directly
        _, _, vt = np.linalg.svd(vectors, full_matrices=False)
        return np.ascontiguousarray(vt[:k].T, dtype=np.float32)
    _, eigenvectors = np.linalg.eigh(vectors.T @ vectors)  # ascending eigenvalues
    return np.ascontiguousarray(eigenvectors[:, ::-1][:, :k], dtype=np.float32)


def principal_directions(descriptors: np.ndarray, masks: np.ndarray, dim: int, seed: int = 0) -> np.ndarray:
    """(D, min(dim, D)) orthonormal directions of largest uncentred variance of the masked descriptors.

    Uncentred, because the stages approximate dot products, not distances. A fixed-seed sample of at most
    ``BASIS_SAMPLE`` masked locations keeps it fast and deterministic.
    """
    flat = descriptors.reshape(-1, descriptors.shape[-1])
    picked = flat[masks.reshape(-1).astype(bool)]
    if len(picked) == 0:
        picked = flat
    if len(picked) > BASIS_SAMPLE:
        picked = picked[np.random.default_rng(seed).choice(len(picked), BASIS_SAMPLE, replace=False)]
    k = min(dim, descriptors.shape[-1])
    directions = top_directions(picked, k)
    if directions.shape[1] < k:  # fewer samples than dimensions: complete the basis
        directions = np.linalg.qr(np.concatenate([directions, np.eye(len(directions))], axis=1))[0][:, :k]
    return np.ascontiguousarray(directions, dtype=np.float32)


def pooled_template_vectors(descriptors: np.ndarray, masks: np.ndarray, cells: int,
                            basis: np.ndarray | None = None) -> np.ndarray:
    """Pooled template vectors: masked descriptors summed per cell / |M|, optionally projected.

    Args:
        descriptors: (N, H, W, D) L2-normalised. masks: (N, H, W) bool. basis: (D, d) or None (= identity).

    Returns:
        (N, cells·cells·d) float32.
    """
    masked = np.where(masks[..., None], descriptors, np.float32(0)).astype(np.float32, copy=False)
    counts = np.maximum(masks.reshape(len(masks), -1).sum(axis=1), 1).astype(np.float32)
    if basis is not None:  # project first: pooling is linear, and d < D makes the pooling cheaper
        masked = masked @ basis
    return pool_cells(masked, cells).reshape(len(masks), -1) / counts[:, None]


def pooled_query_vector(query: np.ndarray, cells: int, basis: np.ndarray | None = None) -> np.ndarray:
    """Pooled query vector: (H, W, D) → per-cell means, optionally projected → (cells·cells·d,) float32.

    The one-object form of what ``shortlist_rows`` computes for every object at once (the tests check the
    stages against the exact score with it)."""
    # float32 on purpose: a float64 vector would make ``coarse @ vector`` upcast the whole template matrix.
    means = cell_means(query, cells)
    if basis is not None:
        means = means @ basis
    return means.reshape(-1).astype(np.float32)


def cell_means(query: np.ndarray, cells: int) -> np.ndarray:
    """(H, W, D) → (cells, cells, D) float32 means over the same blocks as ``pool_cells``."""
    height, width, dim = query.shape
    if height % cells == 0 and width % cells == 0:  # equal blocks: one reshape, no Python loop
        blocks = query.astype(np.float32, copy=False).reshape(cells, height // cells, cells, width // cells, dim)
        return blocks.mean(axis=(1, 3), dtype=np.float32)
    sums = pool_cells(query[None].astype(np.float32), cells)[0]
    sizes = np.outer([len(r) for r in _cell_slices(height, cells)], [len(c) for c in _cell_slices(width, cells)])
    return (sums / sizes[..., None]).astype(np.float32)


def exact_scores(query: np.ndarray, descriptors: np.ndarray, masks: np.ndarray, threshold: float,
                 rows: np.ndarray | None = None) -> np.ndarray:
    """The paper's thresholded masked cosine score, vectorised over templates.

    Args:
        query: (P, D) float32 L2-normalised.
        descriptors: (N, P, D) L2-normalised (any float dtype). masks: (N, P) bool.
        rows: score only these templates, in this order (None: all).

    Returns:
        (N,) or (len(rows),) float32 scores.
    """
    if rows is not None:
        descriptors, masks = descriptors[rows], masks[rows]
    cos = np.einsum("npd,pd->np", descriptors.astype(np.float32, copy=False), query, optimize=True)
    kept = np.where((cos > threshold) & masks, cos, 0.0)
    counts = np.maximum(masks.sum(axis=1), 1)
    return (kept.sum(axis=1) / counts).astype(np.float32)


def score_reference(query: np.ndarray, descriptors: np.ndarray, masks: np.ndarray, threshold: float) -> np.ndarray:
    """Slow, literal implementation of the score, for tests: (H, W, D), (N, H, W, D), (N, H, W) → (N,)."""
    scores = np.zeros(len(descriptors))
    for n in range(len(descriptors)):
        total, count = 0.0, 0
        for i in range(query.shape[0]):
            for j in range(query.shape[1]):
                if not masks[n, i, j]:
                    continue
                count += 1
                a, b = query[i, j].astype(np.float64), descriptors[n, i, j].astype(np.float64)
                c = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
                total += c if c > threshold else 0.0
        scores[n] = total / max(count, 1)
    return scores


def quantise_unit_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, D) float rows → (K, D) int8 codes (absmax 127 per row) and (K,) float32 scales such that
    ``codes[k] · scales[k]`` has unit length: the int8 row's own direction, so cosines stay cosines
    (a zero row gets scale 0)."""
    rows = np.asarray(rows, np.float32)
    peak = np.abs(rows).max(axis=1, keepdims=True) if len(rows) else np.zeros((0, 1), np.float32)
    codes = np.clip(np.round(rows / np.where(peak > 0, peak, 1) * 127), -127, 127).astype(np.int8)
    norms = np.linalg.norm(codes.astype(np.float32), axis=1)
    scales = np.where(norms > 0, 1 / np.maximum(norms, 1e-12), 0).astype(np.float32)
    return codes, scales


@dataclass
class MaskedDescriptors:
    """Templates' descriptors at their mask's locations only, template after template, as int8 rows.

    The exact score reads nothing else, so this layout holds (and reads per query) only the masked share of
    the grid; one byte per value with one scale per row (``quantise_unit_rows``) is what the bank file
    stores too, so ``codes`` may be a memory map of the file (``service/engine/match/bank.py``): only the pages
    of the templates a query scores exactly are then read.

    Attributes:
        codes: (K, D) int8, template n's masked descriptors in rows [offsets[n], offsets[n + 1]), in grid
            order; row k stands for ``codes[k] · scales[k]``, unit length.
        scales: (K,) float32.
        locations: (K,) int16 (int32 above 32,767 locations), each row's location p on the flattened H·W grid.
        offsets: (N + 1,) int64. dense_shape: (P, D), the dense shape of one template: P grid locations of D values.
    """

    codes: np.ndarray
    scales: np.ndarray
    locations: np.ndarray
    offsets: np.ndarray
    dense_shape: tuple[int, int]

    def __post_init__(self) -> None:
        # the kernels take exactly these dtypes; a memory map (writable copy-on-write) passes unchanged
        if self.codes.dtype != np.int8 or not self.codes.flags.c_contiguous:
            self.codes = np.ascontiguousarray(self.codes, dtype=np.int8)
        self.scales = np.ascontiguousarray(self.scales, dtype=np.float32)
        location_type = np.int16 if self.dense_shape[0] <= np.iinfo(np.int16).max else np.int32
        self.locations = np.ascontiguousarray(self.locations, dtype=location_type)
        self.offsets = np.ascontiguousarray(self.offsets, dtype=np.int64)
        check_shape(self.codes, (len(self.scales), self.dense_shape[1]), "codes")
        check_shape(self.locations, (len(self.scales),), "locations")
        if len(self.offsets) < 1 or self.offsets[0] != 0 or self.offsets[-1] != len(self.scales) or (
                np.diff(self.offsets) < 0).any():
            raise InvalidInput("masked descriptor offsets must rise from 0 to the row count")
        self._mapping = mapping_of(self.codes)  # None: the rows are in the process's memory

    def will_read(self, templates: np.ndarray) -> None:
        """Where the rows are memory-mapped from a bank file, have the kernel read ahead, together, those of
        ``templates`` not in the page cache (``mapped.will_need_segments``); nothing for rows in memory."""
        if self._mapping is not None:
            will_need_segments(self._mapping, self.offsets, templates, self.codes.shape[1] * self.codes.itemsize)

    @classmethod
    def from_dense(cls, descriptors: np.ndarray, masks: np.ndarray) -> MaskedDescriptors:
        """(N, P, D) L2-normalised descriptors and (N, P) bool masks → their masked rows, quantised."""
        n, locations, dim = descriptors.shape
        masks = masks.astype(bool)
        offsets = np.concatenate([[0], np.cumsum(masks.sum(axis=1))]).astype(np.int64)
        codes, scales = quantise_unit_rows(descriptors[masks])
        return cls(codes, scales, np.nonzero(masks)[1], offsets, (locations, dim))

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.codes, self.scales, self.locations, self.offsets))

    @property
    def mapped_bytes(self) -> int:
        """Bytes of rows memory-mapped from a bank file (0 for rows in the process's memory)."""
        return 0 if self._mapping is None else self.codes.nbytes

    def mask_sizes(self) -> np.ndarray:
        return np.diff(self.offsets)

    def template_rows(self, template: int) -> tuple[np.ndarray, np.ndarray]:
        """Template ``template``'s masked descriptors as (M, D) float32 unit rows, and their (M,) locations."""
        first, last = self.offsets[template], self.offsets[template + 1]
        return self.codes[first:last].astype(np.float32) * self.scales[first:last, None], self.locations[first:last]

    def pooled(self, basis: np.ndarray, cells: int, height: int, width: int) -> np.ndarray:
        """Every template's pooled vector (``pooled_template_vectors``) from the int8 rows: (N, cells·cells·d)."""
        rows, cols = _cell_slices(height, cells), _cell_slices(width, cells)
        cell_of = np.zeros((height, width), np.int64)
        for i, r in enumerate(rows):
            for j, c in enumerate(cols):
                cell_of[np.ix_(r, c)] = i * len(cols) + j
        n_cells = len(rows) * len(cols)
        template_of_row = np.repeat(np.arange(len(self), dtype=np.int64), self.mask_sizes())
        keys = template_of_row * n_cells + cell_of.reshape(-1)[self.locations]
        weights = self.scales / np.maximum(self.mask_sizes(), 1).astype(np.float32)[template_of_row]
        out = np.zeros((len(self) * n_cells, basis.shape[1]), np.float32)
        basis = np.ascontiguousarray(basis, np.float32)
        for first in range(0, len(self.scales), 1 << 16):  # bounded float32 copies of the rows
            chunk = slice(first, first + (1 << 16))
            add_rows_at(np.ascontiguousarray(self.codes[chunk].astype(np.float32) @ basis), keys[chunk],
                        np.ascontiguousarray(weights[chunk]), out)
        return out.reshape(len(self), -1)

    def scores(self, query: np.ndarray, threshold: float, rows: np.ndarray | None = None) -> np.ndarray:
        """The paper's thresholded masked cosine score of these templates against (P, D) ``query``.

        Args:
            query: (P, D) float32 L2-normalised.
            rows: score only these templates, in this order (None: all).

        Returns:
            (N,) or (len(rows),) float32 scores (0 for a template with an empty mask).
        """
        templates = np.arange(len(self)) if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
        out = np.empty(len(templates), np.float32)
        masked_cosine_scores(self.codes, self.scales, self.locations, self.offsets,
                             np.ascontiguousarray(query, np.float32), templates, np.float32(threshold), out)
        return out


@dataclass
class PreparedBank:
    """One object's templates in the layout the index scores.

    Attributes:
        masked: the descriptors at each template's mask (``MaskedDescriptors``), for the exact stage.
        basis: (D, d) the object's per-location principal directions (d = FINE_STAGE.dim, capped by D).
        fine_codes: (N, G) int8 and fine_scales: (N,) float32, the pooled vectors (G = 7·7·d values) as
            ``codes · scale`` per row (int8: a quarter of the bytes the fine stage gathers, same ranking).
        coarse_basis: (G, r) the pooled vectors' first r principal directions across the templates.
        coarse: (N, r) float32, the pooled vectors projected on them.
        coarse_chain: ``coarse_basis``ᵀ and ``coarse`` in 8 bits, the coarse stage's two products for
            ``QuantisedGemv`` (quantised once here, not at every index rebuild).
    """

    masked: MaskedDescriptors
    basis: np.ndarray
    fine_codes: np.ndarray
    fine_scales: np.ndarray
    coarse_basis: np.ndarray
    coarse: np.ndarray
    coarse_chain: list[QuantisedRows]


def quantise_per_row(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, G) float → (N, G) int8 codes and (N,) float32 scales with ``vectors ≈ codes · scales[:, None]``:
    ``quantise_rows`` with one block per row, its codes made signed for numpy."""
    quantised = quantise_rows(vectors, block=vectors.shape[1])
    codes = quantised.codes.reshape(len(vectors), -1).astype(np.int16) - ZERO_POINT
    return codes.astype(np.int8), quantised.scales


def prepare_bank(descriptors: np.ndarray, masks: np.ndarray) -> PreparedBank:
    """Quantise and pool a dense bank once, when it is added, so queries never convert anything.

    Args:
        descriptors: (N, H, W, D) L2-normalised. masks: (N, H, W) bool.
    """
    check_shape(descriptors, ("N", "H", "W", "D"), "descriptors")
    check_shape(masks, descriptors.shape[:3], "masks")
    n, height, width, dim = descriptors.shape
    masks = masks.astype(bool)
    flat = np.ascontiguousarray(descriptors.reshape(n, height * width, dim), dtype=np.float32)
    basis = principal_directions(flat, masks.reshape(n, -1), FINE_STAGE.dim)
    masked = MaskedDescriptors.from_dense(flat, masks.reshape(n, -1))
    return prepare_masked(masked, basis, (height, width))


def prepare_masked(masked: MaskedDescriptors, basis: np.ndarray, grid: tuple[int, int],
                   coarse_basis: np.ndarray | None = None) -> PreparedBank:
    """The pre-stages of a bank already in its served form (a compact bank file holds ``masked``, ``basis``
    and ``coarse_basis``): pooled vectors from the int8 rows, then the coarse directions (fitted here when
    ``coarse_basis`` is None), the coarse vectors and the 8-bit rows.

    Args:
        masked: the bank's masked rows. basis: (D, d) its per-location principal directions.
        grid: (H, W) the descriptor grid.
    """
    pooled = masked.pooled(basis, FINE_STAGE.cells, *grid)
    if coarse_basis is None:
        coarse_basis = top_directions(pooled, COARSE_RANK)
    coarse_basis = np.ascontiguousarray(coarse_basis, dtype=np.float32)
    coarse = np.ascontiguousarray(pooled @ coarse_basis, dtype=np.float32)
    fine_codes, fine_scales = quantise_per_row(pooled)
    return PreparedBank(masked=masked, basis=np.ascontiguousarray(basis, dtype=np.float32),
                        fine_codes=fine_codes, fine_scales=fine_scales, coarse_basis=coarse_basis, coarse=coarse,
                        coarse_chain=[quantise_rows(coarse_basis.T), quantise_rows(coarse)])
