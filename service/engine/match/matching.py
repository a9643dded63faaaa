"""Masked patch-cosine matching of one query against every template of every object at once.

The paper's score (method-spec §4) for query q and template n with grid mask M_n is
``s(q, n) = (1/|M_n|) · Σ_{p ∈ M_n} c_p · 1[c_p > τ]``, ``c_p = cos(q(p), t_n(p))``, τ = 0.2.

Scoring every template exactly reads N·P·D floats per query (5 GB for 10 objects × 5,418 templates at
120-d), so a cascade picks the few templates worth scoring, **per object** so that no object can crowd
the others out of the shortlist (a single global shortlist did, and cut class accuracy on real LM-O:
``benchmarks/bench_shortlist.py`` measures how often the cascade finds the exhaustive best template and the
right class; docs/experiments.md). Both pre-stages score the *pooled vector* of a template: its masked
descriptors projected on the object's first 32 principal directions, summed over 7×7 cells and divided by
|M_n| (7·7·32 = 1,568 values), against the query's cell means projected the same way.

1. *coarse*: that score on the pooled vectors' first 96 principal directions *across the object's
   templates* — the query's pooled vector is projected on them, then one matrix–vector product scores every
   template, both on 8-bit weights through ONNX Runtime when the index is built with ``int8_coarse``
   (``service/engine/match/quantised_gemv.py``; the stage is memory-bound, and a template costs 108 bytes
   there — 96 codes and 3 scales — against 6,272 for its float32 pooled vector), or, for the few objects of a
   routed or restricted query, on the same 8-bit weights in a compiled loop (``few_coarse_8bit``). Keeps
   ``shortlist`` templates per object;
2. *fine*: the full pooled score for those, from pooled vectors stored as int8 with one scale per row;
   keeps ``exact_per_object`` per object;
3. the exact paper score on what is left (with more than ``exact_objects`` objects, only on the objects
   whose best ``probe`` fine candidates score highest exactly, after an optional shallower ``screen`` of
   every object), from each template's descriptors at its mask's locations only, as int8 unit rows with one
   scale each (``MaskedDescriptors``: what a bank file stores, so they may be a memory map of it); the best
   template overall gives the class.

The fine and exact stages read rows scattered over the index, so they run as compiled loops
(``service/engine/match/kernels.py``) that read each row where it lies instead of gathering copies.

The pre-stages are the un-thresholded score with descriptors averaged per cell, so with one location per
cell and full dimension they equal it exactly (tested). Which objects' cascades run at all is the caller's
choice (``object_ids``): with many objects served, ``routing.py`` picks them. An object's directions come from its own templates,
so each object's stages need nothing from any other object. ``shortlist=0`` scores every template exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from service.engine.checks import check_shape
from service.engine.match.kernels import add_rows_at, blockwise_uint8_gemv, masked_cosine_scores, scaled_int8_dots
from service.engine.match.mapped import mapping_of, will_need_segments
from service.engine.match.quantised_gemv import ZERO_POINT, QuantisedGemv, QuantisedRows, quantise_rows
from service.errors import InvalidInput, NoObjects, ObjectNotFound

logger = logging.getLogger(__name__)

DEFAULT_THRESHOLD = 0.2


@dataclass(frozen=True)
class StageShape:
    """A pre-stage's pooling grid (cells × cells) and projected dimension."""

    cells: int
    dim: int


FINE_STAGE = StageShape(cells=7, dim=32)  # the pooled vectors both pre-stages score
COARSE_RANK = 96  # principal directions of an object's pooled template vectors that the coarse stage keeps
PROBE = 8  # fine-stage best templates per object scored exactly to pick the objects worth scoring fully (Settings.exact_probe)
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
        offsets: (N + 1,) int64. grid: (P, D), the dense shape of one template.
    """

    codes: np.ndarray
    scales: np.ndarray
    locations: np.ndarray
    offsets: np.ndarray
    grid: tuple[int, int]

    def __post_init__(self) -> None:
        # the kernels take exactly these dtypes; a memory map (writable copy-on-write) passes unchanged
        if self.codes.dtype != np.int8 or not self.codes.flags.c_contiguous:
            self.codes = np.ascontiguousarray(self.codes, dtype=np.int8)
        self.scales = np.ascontiguousarray(self.scales, dtype=np.float32)
        location_type = np.int16 if self.grid[0] <= np.iinfo(np.int16).max else np.int32
        self.locations = np.ascontiguousarray(self.locations, dtype=location_type)
        self.offsets = np.ascontiguousarray(self.offsets, dtype=np.int64)
        check_shape(self.codes, (len(self.scales), self.grid[1]), "codes")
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


@dataclass
class ObjectEntry:
    object_id: str
    name: str
    start: int  # first row in the index
    count: int


@dataclass
class BankIndex:
    """All served templates, so the pre-stages score any mix of objects in one pass.

    The pre-stages' rows are stacked (one row per template, in RAM); the exact stage's masked rows stay one
    ``MaskedDescriptors`` per object, never copied together, so that they can be memory maps of the objects'
    bank files.

    Attributes:
        masked: per slot, the object's masked descriptors (``MaskedDescriptors``), int8 unit rows.
        fine_codes, fine_scales: (N, G) int8 and (N,) float32 pooled vectors (``PreparedBank``).
        coarse: (N, r_max) float32 coarse vectors, zero-padded past each object's own rank (what the float32
            path scores; ``r_max`` floats per template, kept so that the index does not depend on ORT);
        coarse_bases: one (G, r) per object; bases: one (D, d) per object.
        template_object: (N,) int row → object slot. objects: one entry per object, rows [start, start + count).
        mask_sizes: (N,) int32 each template's masked location count.
        grid: (P, D) the dense shape of one template.
        slot_of: object id → slot (built once here, not per request).
        coarse_gemv: the coarse stage on 8-bit weights for every object (``QuantisedGemv``), or None = float32.
        few_coarse_8bit: a query's cascade over a few objects (a first stage's, or a client's ``object_ids``)
            runs their coarse stage on their 8-bit chains (``coarse_chains``, a compiled loop) instead of the
            float32 ``coarse``: a quarter of the bytes, and the stage is memory-bound.
    """

    masked: list[MaskedDescriptors]
    fine_codes: np.ndarray
    fine_scales: np.ndarray
    coarse: np.ndarray
    coarse_bases: list[np.ndarray]
    bases: list[np.ndarray]
    template_object: np.ndarray
    objects: list[ObjectEntry] = field(default_factory=list)
    stacked_bases: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    basis_columns: list[tuple[int, int]] = field(default_factory=list)  # per slot, columns of stacked_bases
    coarse_gemv: QuantisedGemv | None = None
    coarse_chains: list[list[QuantisedRows]] = field(default_factory=list)  # per slot, for ``prepared``
    mask_sizes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    grid: tuple[int, int] = (0, 0)
    slot_of: dict[str, int] = field(default_factory=dict)
    read_ahead: bool = False  # advise the mapped rows the exact stage reads (MaskedDescriptors.will_read) first
    few_coarse_8bit: bool = False

    def __post_init__(self) -> None:
        self.slot_of = {entry.object_id: slot for slot, entry in enumerate(self.objects)}
        if self.bases:
            self.stacked_bases = np.ascontiguousarray(np.concatenate(self.bases, axis=1), dtype=np.float32)
            edges = np.cumsum([0] + [b.shape[1] for b in self.bases])
            self.basis_columns = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
        if self.masked:
            self.mask_sizes = np.concatenate([m.mask_sizes() for m in self.masked]).astype(np.int32)
            self.grid = self.masked[0].grid

    @classmethod
    def build(cls, banks: list[tuple[str, str, PreparedBank]], int8_coarse: bool = False,
              threads: int = 1) -> BankIndex:
        """Stack banks given as (object_id, name, prepare_bank(...)) in one index.

        ``int8_coarse`` runs the coarse stage on 8-bit weights with ``threads`` ORT threads (float32 numpy
        if ONNX Runtime cannot)."""
        if not banks:
            return cls([], np.zeros((0, 0), np.int8), np.zeros(0, np.float32), np.zeros((0, 0), np.float32),
                       [], [], np.zeros(0, np.int32), [])
        objects, start = [], 0
        for object_id, name, prepared in banks:
            objects.append(ObjectEntry(object_id, name, start, len(prepared.masked)))
            start += len(prepared.masked)
        owner = np.concatenate([np.full(len(p.masked), slot, np.int32) for slot, (_, _, p) in enumerate(banks)])
        rank = max(p.coarse.shape[1] for _, _, p in banks)
        coarse = np.zeros((start, rank), np.float32)
        for entry, (_, _, p) in zip(objects, banks):
            coarse[entry.start:entry.start + entry.count, :p.coarse.shape[1]] = p.coarse
        gemv = None
        if int8_coarse:
            try:
                gemv = QuantisedGemv([p.coarse_chain for _, _, p in banks], threads)
            except Exception as exc:  # an ORT build without MatMulNBits: float32 ranks nearly the same
                logger.warning("8-bit coarse stage unavailable (%s); using float32", exc)
        return cls(
            [p.masked for _, _, p in banks],
            np.concatenate([p.fine_codes for _, _, p in banks]),
            np.concatenate([p.fine_scales for _, _, p in banks]),
            coarse,
            [p.coarse_basis for _, _, p in banks],
            [p.basis for _, _, p in banks],
            owner,
            objects,
            coarse_gemv=gemv,
            coarse_chains=[p.coarse_chain for _, _, p in banks],
        )

    def __len__(self) -> int:
        return len(self.template_object)

    def prepared(self, slot: int) -> PreparedBank:
        """Object ``slot``'s ``PreparedBank`` as views into this index's arrays (what ``build`` stacked from
        it, without a second copy)."""
        entry = self.objects[slot]
        rows = slice(entry.start, entry.start + entry.count)
        coarse_basis = self.coarse_bases[slot]
        return PreparedBank(masked=self.masked[slot], basis=self.bases[slot], fine_codes=self.fine_codes[rows],
                            fine_scales=self.fine_scales[rows], coarse_basis=coarse_basis,
                            coarse=self.coarse[rows, :coarse_basis.shape[1]], coarse_chain=self.coarse_chains[slot])

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays the index holds in numpy, memory-mapped masked rows included (its ORT session
        holds a copy of the 8-bit coarse weights; the numpy one is kept to rebuild the index)."""
        chains = [array for chain in self.coarse_chains for rows in chain for array in (rows.codes, rows.scales)]
        arrays = [self.fine_codes, self.fine_scales, self.coarse, self.template_object, self.mask_sizes,
                  self.stacked_bases, *self.coarse_bases, *self.bases, *chains]
        return sum(a.nbytes for a in arrays) + sum(m.nbytes for m in self.masked)

    def template_rows(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """Index row ``row``'s masked descriptors, (M, D) float32 unit rows, and their (M,) grid locations."""
        slot = int(self.template_object[row])
        return self.masked[slot].template_rows(row - self.objects[slot].start)

    def exact_scores(self, query: np.ndarray, rows: np.ndarray, threshold: float) -> np.ndarray:
        """The exact score of (P, D) ``query`` against index rows ``rows``, in their order: one kernel call
        per object met (each object's rows are its own array)."""
        rows = np.asarray(rows, np.int64)
        out = np.empty(len(rows), np.float32)
        if not len(rows):
            return out
        slots = self.template_object[rows]
        order = np.argsort(slots, kind="stable")
        sorted_slots = slots[order]
        edges = np.flatnonzero(np.diff(sorted_slots)) + 1
        groups = [(int(slots[group[0]]), group) for group in np.split(order, edges)]
        if self.read_ahead:  # every object's reads queued before the first is waited for
            for slot, group in groups:
                self.masked[slot].will_read(rows[group] - self.objects[slot].start)
        for slot, group in groups:
            out[group] = self.masked[slot].scores(query, threshold, rows[group] - self.objects[slot].start)
        return out

    def slots_for(self, object_ids: list[str] | None) -> list[int]:
        """Object slots of the listed objects (None = all); unknown ids raise ObjectNotFound."""
        if object_ids is None:
            return list(range(len(self.objects)))
        missing = [i for i in object_ids if i not in self.slot_of]
        if missing:
            raise ObjectNotFound(f"unknown object id(s): {', '.join(missing)}")
        return [self.slot_of[i] for i in dict.fromkeys(object_ids)]

    def rows_for(self, object_ids: list[str] | None) -> np.ndarray | None:
        """Row indices of the listed objects (None = all rows); unknown ids raise ObjectNotFound."""
        if object_ids is None:
            return None
        return self.rows_of_slots(self.slots_for(object_ids))

    def rows_of_slots(self, slots: list[int]) -> np.ndarray:
        return np.concatenate([self._rows(slot) for slot in slots]) if slots else np.zeros(0, np.int64)

    def _rows(self, slot: int) -> np.ndarray:
        entry = self.objects[slot]
        return np.arange(entry.start, entry.start + entry.count)


@dataclass
class Match:
    row: int  # row in the BankIndex
    object_slot: int
    template_index: int  # index within the object's bank
    score: float


def _best(scores: np.ndarray, keep: int) -> np.ndarray:
    """Indices of the ``keep`` largest scores, unordered."""
    return np.argpartition(-scores, keep - 1)[:keep]


def shortlist_rows(query: np.ndarray, index: BankIndex, slots: list[int], shortlist: int,
                   exact_per_object: int) -> list[np.ndarray]:
    """Rows worth scoring exactly, one array per slot, best fine score first: per object, ``shortlist`` by
    the coarse stage, then ``exact_per_object`` of those by the fine stage (see the module docstring).
    Objects with at most ``exact_per_object`` templates pass whole; objects with at most twice
    ``shortlist`` skip the coarse cut, which would discard too few to pay for itself: every template of
    theirs gets the fine score."""
    # Every object's pooled query vector from one matmul against the stacked bases, not one per object;
    # ascontiguousarray: contiguous vectors for the BLAS and ORT calls.
    means = cell_means(query, FINE_STAGE.cells).reshape(-1, query.shape[-1])
    pooled: dict[int, np.ndarray] = {}
    coarse_by_slot = None
    few = len(slots) * 4 < len(index.objects)
    if few:  # a first stage picked these few: project on their bases only
        for slot in slots:
            pooled[slot] = np.ascontiguousarray(means @ index.bases[slot]).ravel()
    else:
        projected = means @ index.stacked_bases
        pooled = {slot: np.ascontiguousarray(projected[:, start:stop]).ravel()
                  for slot, (start, stop) in enumerate(index.basis_columns)}
        if index.coarse_gemv is not None:  # one ORT call scores every object's coarse stage
            coarse_by_slot = index.coarse_gemv([pooled[slot] for slot in range(len(index.objects))])
    shortlisted = []
    for slot in slots:
        entry = index.objects[slot]
        if entry.count <= 2 * shortlist:
            shortlisted.append(np.arange(entry.start, entry.start + entry.count))
            continue
        if coarse_by_slot is not None:
            coarse = coarse_by_slot[slot]
        elif few and index.few_coarse_8bit:
            coarse = _chain_product(index.coarse_chains[slot], pooled[slot])
        else:
            coarse_basis = index.coarse_bases[slot]
            coarse = index.coarse[entry.start:entry.start + entry.count, :coarse_basis.shape[1]] @ (
                pooled[slot] @ coarse_basis)
        shortlisted.append(entry.start + _best(coarse, shortlist))
    # the fine stage for every object in one compiled pass, each row against its own object's pooled query
    sizes = [len(rows) for rows in shortlisted]
    rows = np.concatenate(shortlisted)
    fine = np.empty(len(rows), np.float32)
    scaled_int8_dots(index.fine_codes, index.fine_scales, rows, np.repeat(np.arange(len(slots)), sizes),
                     np.stack([pooled[slot] for slot in slots]), fine)
    picked = []
    for object_rows, object_fine in zip(shortlisted, np.split(fine, np.cumsum(sizes)[:-1])):
        keep = _best(object_fine, min(exact_per_object, len(object_fine)))
        picked.append(object_rows[keep[np.argsort(-object_fine[keep], kind="stable")]])
    return picked


def _chain_product(chain: list[QuantisedRows], vector: np.ndarray) -> np.ndarray:
    """``chain``'s matrices applied to ``vector`` in turn (``QuantisedGemv``'s product, as a compiled loop)."""
    for rows in chain:
        padded = vector
        if len(vector) != rows.blocks * rows.block:  # the codes' last block runs past the columns
            padded = np.zeros(rows.blocks * rows.block, np.float32)
            padded[:len(vector)] = vector
        vector = np.empty(rows.rows, np.float32)
        blockwise_uint8_gemv(rows.codes, rows.scales, np.ascontiguousarray(padded, np.float32), vector)
    return vector


def _exact(query: np.ndarray, index: BankIndex, rows: np.ndarray, threshold: float) -> np.ndarray:
    return index.exact_scores(query.reshape(-1, query.shape[-1]), rows, threshold)


@dataclass(frozen=True)
class ScoredTemplates:
    """Every template the cascade scored exactly for one query: index rows and their paper scores. The
    best few are the matches; the rest are the evidence the confidence reads (the best other object, the
    best template of another pose)."""

    rows: np.ndarray  # (M,) int rows of the BankIndex
    scores: np.ndarray  # (M,) float32


def score_templates(
    query: np.ndarray,
    index: BankIndex,
    object_ids: list[str] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    shortlist: int = 128,
    exact_per_object: int = 32,
    exact_objects: int = 2,
    probe: int = PROBE,
    screen: tuple[int, int] | None = None,
) -> ScoredTemplates:
    """The templates worth scoring for one query, scored exactly (arguments as ``match``'s)."""
    if len(index) == 0:
        raise NoObjects("no object is registered and ready; register one with POST /objects")
    if shortlist < 0 or exact_per_object < 1 or exact_objects < 1 or probe < 1:
        raise InvalidInput(f"shortlist must be >= 0, exact_per_object, exact_objects and probe >= 1, got "
                           f"{shortlist}, {exact_per_object}, {exact_objects}, {probe}")
    if screen is not None and (screen[0] < 1 or screen[1] < exact_objects):
        raise InvalidInput(f"screen must score >= 1 template of each object and keep >= exact_objects "
                           f"({exact_objects}) objects, got {screen}")
    height, width, dim = query.shape
    if index.grid != (height * width, dim):
        raise InvalidInput(f"query grid {query.shape} does not match the bank grid {index.grid}")
    query = query.astype(np.float32, copy=False)
    slots = index.slots_for(object_ids)
    if shortlist == 0:
        rows = index.rows_for(object_ids)
        candidates = np.arange(len(index)) if rows is None else rows
        scores = _exact(query, index, candidates, threshold)
    else:
        per_object = shortlist_rows(query, index, slots, shortlist, min(exact_per_object, shortlist))
        if len(per_object) <= exact_objects:
            candidates = np.concatenate(per_object)
            scores = _exact(query, index, candidates, threshold)
        else:
            stages = [(probe, exact_objects)]
            if screen is not None and screen[1] < len(per_object):
                stages.insert(0, screen)
            candidates, scores = _probed(query, index, per_object, stages, threshold)
    return ScoredTemplates(np.asarray(candidates), np.asarray(scores, np.float32))


def _probed(query: np.ndarray, index: BankIndex, per_object: list[np.ndarray], stages: list[tuple[int, int]],
            threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact scores of the objects a probe keeps: at each (depth, keep) stage, every object still in is
    scored exactly on its best ``depth`` fine candidates (those an earlier stage scored are not scored again)
    and the ``keep`` whose best exact score is highest stay in; the last stage's objects then get the rest of
    their candidates scored. Returns the rows and scores of the kept objects only: probe rows first, object
    by object, then the rest."""
    alive = np.arange(len(per_object))
    done = np.zeros(len(per_object), np.int64)  # leading candidates of each object scored so far
    best = np.full(len(per_object), -np.inf, np.float32)
    rows_of: list[list[np.ndarray]] = [[] for _ in per_object]
    scores_of: list[list[np.ndarray]] = [[] for _ in per_object]
    for depth, keep in stages:
        parts = [per_object[i][done[i]:depth] for i in alive]
        flat = np.concatenate(parts)
        part_scores_all = np.split(_exact(query, index, flat, threshold), np.cumsum([len(p) for p in parts])[:-1])
        for i, part_rows, part_scores in zip(alive, parts, part_scores_all):
            if len(part_rows):
                rows_of[i].append(part_rows)
                scores_of[i].append(part_scores)
                best[i] = max(best[i], float(part_scores.max()))
                done[i] += len(part_rows)
        alive = alive[_best(best[alive], min(keep, len(alive)))]
    rest = [per_object[i][done[i]:] for i in alive]
    rest_flat = np.concatenate(rest)
    candidates = np.concatenate([row for i in alive for row in rows_of[i]] + [rest_flat])
    scores = np.concatenate([s for i in alive for s in scores_of[i]]
                            + [_exact(query, index, rest_flat, threshold) if len(rest_flat) else np.zeros(0, np.float32)])
    return candidates, scores


def top_matches(index: BankIndex, scored: ScoredTemplates, top_k: int) -> list[Match]:
    """The ``top_k`` best of ``scored``, best first."""
    if top_k < 1:
        raise InvalidInput(f"top_k must be >= 1, got {top_k}")
    k = min(top_k, len(scored.rows))
    best = _best(scored.scores, k)
    best = best[np.argsort(-scored.scores[best], kind="stable")]
    out = []
    for b in best:
        row = int(scored.rows[b])
        slot = int(index.template_object[row])
        out.append(Match(row, slot, row - index.objects[slot].start, float(scored.scores[b])))
    return out


def match(
    query: np.ndarray,
    index: BankIndex,
    top_k: int = 1,
    object_ids: list[str] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    shortlist: int = 128,
    exact_per_object: int = 32,
    exact_objects: int = 2,
    probe: int = PROBE,
    screen: tuple[int, int] | None = None,
) -> list[Match]:
    """Best ``top_k`` templates for one query, best first.

    Args:
        query: (H, W, D) float32 L2-normalised query descriptors.
        index: the stacked banks.
        object_ids: restrict the search to these objects (None: all).
        shortlist: templates per object kept by the coarse stage; 0 scores every template exactly.
        exact_per_object: templates per object kept by the fine stage and scored exactly.
        exact_objects: with more objects than this, only the ``exact_objects`` whose best ``probe`` fine
            candidates score highest exactly get all their candidates scored, so the exact stage's cost
            stops growing with the number of objects.
        probe: fine candidates per object scored exactly to choose those objects.
        screen: (depth, objects): with more than ``objects`` objects, a first, shallower probe: each object's
            best ``depth`` fine candidates scored exactly, and only the ``objects`` best go on to the probe
            (whose rows then include those already scored). None: every object goes to the probe.
    """
    if top_k < 1:
        raise InvalidInput(f"top_k must be >= 1, got {top_k}")
    scored = score_templates(query, index, object_ids, threshold, shortlist, exact_per_object, exact_objects,
                             probe, screen)
    return top_matches(index, scored, top_k)
