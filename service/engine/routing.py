"""The first stage across objects: which few objects' cascades a query is worth, from one approximate
nearest-neighbour search over every served template (``usearch``'s HNSW graph).

The per-object cascade (``matching.py``) costs every served object a coarse pass per query, so its cost
grows with the number of objects. With many objects served, this stage first picks ``objects`` of them and
only their cascades run: the search visits a few thousand graph nodes whatever the template count.

Each template gets one *global* vector, the same kind of pooled vector the pre-stages score but in one
space shared by every object: its masked descriptors projected on ``DESCRIPTOR_DIM`` principal directions
of the descriptors, summed per cell of a ``CELLS`` × ``CELLS`` grid and divided by the mask's size, then
projected on the ``VECTOR_DIM`` principal directions of those vectors. The query's vector is its cell
means projected the same way, so their inner product approximates the un-thresholded score. The two bases
are fitted once, on a fixed-seed sample of the objects served when the stage first switches on (it is on
only with more than 4 × ``objects`` objects served), and kept: objects added later are projected on them.
A query's objects are those of its ``candidates`` nearest templates (by inner product), ranked by their best.
The graph is searched with a wide expansion (1,024 candidates kept while searching): inner product is not a
metric, and a narrow search missed the query's object noticeably more often (docs/results.md).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from service.engine.matching import BankIndex, MaskedDescriptors, cell_means, principal_directions, top_directions

CELLS = 7
DESCRIPTOR_DIM = 32
VECTOR_DIM = 64
FIT_OBJECTS = 64  # objects whose templates the global bases are fitted on, at most
FIT_TEMPLATES = 256  # templates per object in that fit
_TEMPLATE_BITS = 24  # a key is (object serial << 24) | template index


class ObjectRouter:
    """Picks the objects a query's cascade scores; thread-safe. Off (``route`` returns None) with
    ``objects`` = 0 or at most 4 × ``objects`` objects served.

    Args:
        objects: objects passed on per query (0 = off). candidates: nearest templates searched.
        grid: (H, W) the descriptor grid.
    """

    def __init__(self, objects: int, candidates: int, grid: tuple[int, int], connectivity: int = 16,
                 expansion_add: int = 64, expansion_search: int = 1024):
        self.objects = objects
        self.candidates = max(candidates, objects)
        self.grid = grid
        self._hnsw = (connectivity, expansion_add, expansion_search)
        self._lock = threading.Lock()
        self._descriptor_basis: np.ndarray | None = None
        self._vector_basis: np.ndarray | None = None
        self._index: Any = None  # usearch.index.Index once fitted (imported then)
        self._serials: dict[str, int] = {}  # object id → serial of its keys in the graph
        self._object_of_serial: dict[int, str] = {}
        self._counts: dict[str, int] = {}
        self._next_serial = 0

    def routes(self, served: int) -> bool:
        """Whether the stage is on with ``served`` objects served."""
        return self.objects > 0 and served > 4 * self.objects

    @property
    def fitted(self) -> bool:
        return self._index is not None

    def __len__(self) -> int:
        return 0 if self._index is None else len(self._index)

    def template_vectors(self, masked: MaskedDescriptors) -> np.ndarray:
        """(N, VECTOR_DIM) float32 global vectors of one object's templates (the stage must be fitted)."""
        assert self._descriptor_basis is not None and self._vector_basis is not None, "fit first"
        pooled = masked.pooled(self._descriptor_basis, CELLS, *self.grid)
        return np.ascontiguousarray(pooled @ self._vector_basis, dtype=np.float32)

    def query_vector(self, query: np.ndarray) -> np.ndarray:
        """(VECTOR_DIM,) float32 global vector of an (H, W, D) query."""
        assert self._descriptor_basis is not None and self._vector_basis is not None, "fit first"
        means = cell_means(query, CELLS) @ self._descriptor_basis
        return np.ascontiguousarray(means.reshape(-1) @ self._vector_basis, dtype=np.float32)

    def _fit(self, parts: list[MaskedDescriptors]) -> None:
        rng = np.random.default_rng(0)
        picked = [parts[i] for i in sorted(rng.choice(len(parts), min(FIT_OBJECTS, len(parts)), replace=False))]
        samples = []
        for masked in picked:
            rows = rng.choice(len(masked.scales), min(len(masked.scales), 2_000), replace=False)
            samples.append(masked.codes[np.sort(rows)].astype(np.float32) * masked.scales[np.sort(rows), None])
        sample = np.concatenate(samples)
        self._descriptor_basis = principal_directions(sample[:, None, :], np.ones((len(sample), 1), bool),
                                                      DESCRIPTOR_DIM)
        pooled = []
        for masked in picked:
            templates = np.sort(rng.choice(len(masked), min(len(masked), FIT_TEMPLATES), replace=False))
            pooled.append(_subset(masked, templates).pooled(self._descriptor_basis, CELLS, *self.grid))
        self._vector_basis = top_directions(np.concatenate(pooled), VECTOR_DIM)
        from usearch.index import Index

        connectivity, expansion_add, expansion_search = self._hnsw
        self._index = Index(ndim=self._vector_basis.shape[1], metric="ip", dtype="f16", connectivity=connectivity,
                            expansion_add=expansion_add, expansion_search=expansion_search)

    def add(self, objects: list[tuple[str, MaskedDescriptors]], index: BankIndex) -> None:
        """Add these objects' templates (``index`` is the engine's index with them in it: the first time the
        stage switches on, every object of ``index`` is added and the bases are fitted on them)."""
        with self._lock:
            if self._index is None:
                if not self.routes(len(index.objects)):
                    return
                objects = [(entry.object_id, index.masked[slot]) for slot, entry in enumerate(index.objects)]
                self._fit([masked for _, masked in objects])
            for object_id, masked in objects:
                self._remove(object_id)
                serial = self._next_serial
                self._next_serial += 1
                keys = (np.uint64(serial) << np.uint64(_TEMPLATE_BITS)) + np.arange(len(masked), dtype=np.uint64)
                assert self._index is not None
                self._index.add(keys, self.template_vectors(masked), threads=0)  # 0: every core (start-up)
                self._serials[object_id], self._object_of_serial[serial] = serial, object_id
                self._counts[object_id] = len(masked)

    def remove(self, object_id: str) -> None:
        with self._lock:
            self._remove(object_id)

    def _remove(self, object_id: str) -> None:
        serial = self._serials.pop(object_id, None)
        if serial is None or self._index is None:
            return
        del self._object_of_serial[serial]
        count = self._counts.pop(object_id)
        self._index.remove((np.uint64(serial) << np.uint64(_TEMPLATE_BITS)) + np.arange(count, dtype=np.uint64))

    def route(self, query: np.ndarray, index: BankIndex) -> list[str] | None:
        """The ids of the ``objects`` served objects whose templates lie nearest (H, W, D) ``query``, best
        first; None (every object) while the stage is off for ``index``."""
        if not self.routes(len(index.objects)) or self._index is None:
            return None
        vector = self.query_vector(query.astype(np.float32, copy=False))
        with self._lock:
            found = self._index.search(vector, self.candidates, threads=1)
            keys = np.asarray(found.keys, np.uint64)
            owners = [self._object_of_serial.get(int(serial)) for serial in (keys >> np.uint64(_TEMPLATE_BITS))]
        picked: list[str] = []
        for owner in owners:  # nearest first, so each object's first key is its best
            if owner is not None and owner in index.slot_of and owner not in picked:
                picked.append(owner)
                if len(picked) == self.objects:
                    break
        return picked or None


def _subset(masked: MaskedDescriptors, templates: np.ndarray) -> MaskedDescriptors:
    """The masked rows of some templates only, as their own ``MaskedDescriptors``."""
    rows = np.concatenate([np.arange(masked.offsets[t], masked.offsets[t + 1]) for t in templates])
    sizes = masked.mask_sizes()[templates]
    return MaskedDescriptors(masked.codes[rows], masked.scales[rows], masked.locations[rows],
                             np.concatenate([[0], np.cumsum(sizes)]), masked.grid)
