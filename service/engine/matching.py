"""Masked patch-cosine matching of one query against every template of every object at once.

The paper's score (method-spec §4) for query q and template n with grid mask M_n is
``s(q, n) = (1/|M_n|) · Σ_{p ∈ M_n} c_p · 1[c_p > τ]``, ``c_p = cos(q(p), t_n(p))``, τ = 0.2.

Two stages keep a query cheap when banks hold tens of thousands of templates (views × in-plane copies):
1. a shortlist by one matrix–vector product over pooled descriptors: each template's masked descriptors
   summed over coarse cells and divided by |M_n|, against the query's cell means — the un-thresholded
   score with descriptors averaged per cell;
2. the exact paper score on the shortlist only.
``shortlist=0`` scores every template exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.engine.checks import check_shape
from service.errors import InvalidInput, NoObjects, ObjectNotFound

DEFAULT_THRESHOLD = 0.2


def l2_normalise(descriptors: np.ndarray, axis: int = -1, eps: float = 1e-6) -> np.ndarray:
    """Unit-length descriptors along ``axis`` (zero vectors stay zero)."""
    norm = np.linalg.norm(descriptors, axis=axis, keepdims=True)
    return descriptors / np.maximum(norm, eps)


def pool_cells(x: np.ndarray, cells: int) -> np.ndarray:
    """Sum a (N, H, W, C) grid over ``cells`` × ``cells`` near-equal blocks → (N, cells, cells, C)."""
    _, height, width, _ = x.shape
    rows = np.array_split(np.arange(height), cells)
    cols = np.array_split(np.arange(width), cells)
    row_sums = np.stack([x[:, r].sum(axis=1) for r in rows], axis=1)
    return np.stack([row_sums[:, :, c].sum(axis=2) for c in cols], axis=2)


def coarse_template_vectors(descriptors: np.ndarray, masks: np.ndarray, cells: int) -> np.ndarray:
    """Stage-1 template vectors: masked descriptors summed per cell / |M|.

    Args:
        descriptors: (N, H, W, D) L2-normalised. masks: (N, H, W) bool.

    Returns:
        (N, cells·cells·D) float32.
    """
    masked = descriptors.astype(np.float32) * masks[..., None]
    counts = np.maximum(masks.reshape(len(masks), -1).sum(axis=1), 1).astype(np.float32)
    pooled = pool_cells(masked, cells).reshape(len(masks), -1)
    return pooled / counts[:, None]


def coarse_query_vector(query: np.ndarray, cells: int) -> np.ndarray:
    """Stage-1 query vector: (H, W, D) → per-cell means (cells·cells·D,) float32."""
    height, width, _ = query.shape
    sums = pool_cells(query[None].astype(np.float32), cells)[0]
    cell_sizes = np.outer([len(r) for r in np.array_split(np.arange(height), cells)],
                          [len(c) for c in np.array_split(np.arange(width), cells)])
    # float32 on purpose: a float64 vector would make ``coarse @ vector`` upcast the whole template matrix.
    return (sums / cell_sizes[..., None]).reshape(-1).astype(np.float32)


def exact_scores(query: np.ndarray, descriptors: np.ndarray, masks: np.ndarray, threshold: float) -> np.ndarray:
    """The paper's thresholded masked cosine score, vectorised over templates.

    Args:
        query: (P, D) float32 L2-normalised.
        descriptors: (N, P, D) L2-normalised (any float dtype). masks: (N, P) bool.

    Returns:
        (N,) float32 scores.
    """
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


@dataclass
class PreparedBank:
    """One object's templates in the layout the index scores: (N, P, D) float32, (N, P) bool, (N, G) coarse."""

    descriptors: np.ndarray
    masks: np.ndarray
    coarse: np.ndarray
    cells: int


def prepare_bank(descriptors: np.ndarray, masks: np.ndarray, cells: int = 4) -> PreparedBank:
    """Flatten and upcast a bank once, when it is added, so queries never convert anything.

    Args:
        descriptors: (N, H, W, D) L2-normalised. masks: (N, H, W) bool.
    """
    check_shape(descriptors, ("N", "H", "W", "D"), "descriptors")
    check_shape(masks, descriptors.shape[:3], "masks")
    n, height, width, dim = descriptors.shape
    return PreparedBank(
        descriptors=np.ascontiguousarray(descriptors.reshape(n, height * width, dim), dtype=np.float32),
        masks=masks.reshape(n, height * width).astype(bool),
        coarse=coarse_template_vectors(descriptors, masks, cells),
        cells=cells,
    )


@dataclass
class ObjectEntry:
    object_id: str
    name: str
    start: int  # first row in the index
    count: int


@dataclass
class BankIndex:
    """All served templates stacked, so one query is scored against everything in one pass.

    Attributes:
        descriptors: (N, P, D) float32 L2-normalised (float32 in memory: numpy's float16→float32 cast
            costs more than the scoring itself). masks: (N, P) bool.
        coarse: (N, G) float32 stage-1 vectors. template_object: (N,) int row → object slot.
        objects: one entry per object, rows [start, start + count).
    """

    cells: int
    descriptors: np.ndarray
    masks: np.ndarray
    coarse: np.ndarray
    template_object: np.ndarray
    objects: list[ObjectEntry] = field(default_factory=list)

    @classmethod
    def build(cls, banks: list[tuple[str, str, "PreparedBank"]], cells: int = 4) -> "BankIndex":
        """Stack banks given as (object_id, name, prepare_bank(...)) in one index."""
        if not banks:
            return cls(cells, np.zeros((0, 0, 0), np.float32), np.zeros((0, 0), bool),
                       np.zeros((0, 0), np.float32), np.zeros(0, np.int32), [])
        objects, start = [], 0
        for object_id, name, prepared in banks:
            if prepared.cells != cells:
                raise InvalidInput(f"bank of {object_id} was prepared with {prepared.cells} cells, index uses {cells}")
            objects.append(ObjectEntry(object_id, name, start, len(prepared.descriptors)))
            start += len(prepared.descriptors)
        owner = np.concatenate([np.full(len(p.descriptors), slot, np.int32) for slot, (_, _, p) in enumerate(banks)])
        return cls(
            cells,
            np.concatenate([p.descriptors for _, _, p in banks]),
            np.concatenate([p.masks for _, _, p in banks]),
            np.concatenate([p.coarse for _, _, p in banks]),
            owner,
            objects,
        )

    def __len__(self) -> int:
        return len(self.template_object)

    def rows_for(self, object_ids: list[str] | None) -> np.ndarray | None:
        """Row indices of the listed objects (None = all rows); unknown ids raise ObjectNotFound."""
        if object_ids is None:
            return None
        known = {o.object_id: o for o in self.objects}
        missing = [i for i in object_ids if i not in known]
        if missing:
            raise ObjectNotFound(f"unknown object id(s): {', '.join(missing)}")
        return np.concatenate([np.arange(known[i].start, known[i].start + known[i].count) for i in object_ids])


@dataclass
class Match:
    row: int  # row in the BankIndex
    object_slot: int
    template_index: int  # index within the object's bank
    score: float


def match(
    query: np.ndarray,
    index: BankIndex,
    top_k: int = 1,
    object_ids: list[str] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    shortlist: int = 512,
) -> list[Match]:
    """Best ``top_k`` templates for one query, best first.

    Args:
        query: (H, W, D) float32 L2-normalised query descriptors.
        index: the stacked banks.
        object_ids: restrict the search to these objects (None: all).
        shortlist: templates kept by stage 1 for exact scoring; 0 scores every template exactly.
    """
    if len(index) == 0:
        raise NoObjects("no object is registered and ready; register one with POST /objects")
    if top_k < 1:
        raise InvalidInput(f"top_k must be >= 1, got {top_k}")
    height, width, dim = query.shape
    if index.descriptors.shape[1:] != (height * width, dim):
        raise InvalidInput(f"query grid {query.shape} does not match the bank grid {index.descriptors.shape[1:]}")
    rows = index.rows_for(object_ids)
    candidates = np.arange(len(index)) if rows is None else rows
    if 0 < shortlist < len(candidates):
        coarse = index.coarse if rows is None else index.coarse[rows]
        stage1 = coarse @ coarse_query_vector(query, index.cells)
        keep = np.argpartition(-stage1, shortlist - 1)[:shortlist]
        candidates = candidates[keep]
    flat_query = query.reshape(-1, dim).astype(np.float32)
    scores = exact_scores(flat_query, index.descriptors[candidates], index.masks[candidates], threshold)
    k = min(top_k, len(candidates))
    best = np.argpartition(-scores, k - 1)[:k]
    best = best[np.argsort(-scores[best], kind="stable")]
    out = []
    for b in best:
        row = int(candidates[b])
        slot = int(index.template_object[row])
        out.append(Match(row, slot, row - index.objects[slot].start, float(scores[b])))
    return out
