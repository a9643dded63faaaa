"""The first stage across objects: which few objects' cascades a query is worth, from one approximate
nearest-neighbour search over every served template (an inverted-file index, FAISS ``IndexIVFScalarQuantizer``).

The per-object cascade (``matching.py``) costs every served object a coarse pass per query, so its cost
grows with the number of objects. With many objects served, this stage first picks ``objects`` of them and
only their cascades run.

Each template gets one *global* vector, the same kind of pooled vector the pre-stages score but in one
space shared by every object: its masked descriptors projected on ``DESCRIPTOR_DIM`` principal directions
of the descriptors, summed per cell of a ``CELLS`` × ``CELLS`` grid and divided by the mask's size, then
projected on the ``VECTOR_DIM`` principal directions of those vectors. The query's vector is its cell
means projected the same way, so their inner product approximates the un-thresholded score. The two bases
are fitted once, on a fixed-seed sample of the objects served when the stage first switches on (it is on
only with more than 2 × ``objects`` objects served), and kept: objects added later are projected on them.
A query's objects are those of its nearest templates (by inner product), ranked by their best: as many as
``routed_objects`` gives for the objects served (a share of them, between a floor and a cap: among more close
objects the query's own ranks lower, so more must be passed on to find it), from ``candidates_per_object``
nearest templates per object passed on.

The vectors are stored in float16 in ``lists`` inverted lists (k-means cells by inner product, trained on the
vectors served at switch-on, also kept), and a search scans the ``probes`` lists whose centres score highest:
the exact inner product on a share ``probes / lists`` of the templates, plus one scan of the centres. An HNSW
graph over inner products (usearch, before) searched faster but lost the query's object among many close
objects more often than the exhaustive ranking of the same vectors (docs/experiments.md has the comparison).
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from service.engine.match.matching import BankIndex, MaskedDescriptors, cell_means, principal_directions, top_directions

CELLS = 7
DESCRIPTOR_DIM = 64
VECTOR_DIM = 256
FIT_OBJECTS = 64  # objects whose templates the global bases are fitted on, at most
FIT_TEMPLATES = 256  # templates per object in that fit
LISTS = 4096  # inverted lists at most; fewer while fewer than TRAIN_PER_LIST vectors per list are served
TRAIN_PER_LIST = 39  # FAISS's floor of training vectors per k-means centre
TRAIN_SAMPLE_PER_LIST = 64  # the k-means runs on at most this many vectors per list (a fixed-seed sample)
PROBES = 64
_TEMPLATE_BITS = 24  # a key is (object serial << 24) | template index


class ObjectRouter:
    """Picks the objects a query's cascade scores; thread-safe. Off (``route`` returns None) with
    ``objects`` = 0 or at most 2 × ``objects`` objects served.

    Args:
        objects: the fewest objects passed on per query (0 = off). objects_max, share: with more objects
            served, ``share`` of them are passed on, up to ``objects_max`` (``routed_objects``).
        candidates_per_object: nearest templates searched per object passed on.
        grid: (H, W) the descriptor grid. lists, probes: the inverted file's lists at most, and those a
            search scans.
    """

    def __init__(self, objects: int, candidates_per_object: int, grid: tuple[int, int], lists: int = LISTS,
                 probes: int = PROBES, objects_max: int = 0, share: float = 0.0):
        self.objects = objects
        self.objects_max = max(objects_max, objects)
        self.share = share
        self.candidates_per_object = max(candidates_per_object, 1)
        self.grid = grid
        self.lists, self.probes = lists, probes
        self._lock = threading.Lock()
        self._descriptor_basis: np.ndarray | None = None
        self._vector_basis: np.ndarray | None = None
        self._index: Any = None  # faiss.IndexIVFScalarQuantizer once fitted (imported then)
        self._serials: dict[str, int] = {}  # object id → serial of its keys in the index
        self._object_of_serial: dict[int, str] = {}
        self._counts: dict[str, int] = {}
        self._next_serial = 0

    def routes(self, served: int) -> bool:
        """Whether the stage is on with ``served`` objects served."""
        return self.objects > 0 and served > 2 * self.objects

    def routed_objects(self, served: int) -> int:
        """How many objects a query is passed on to with ``served`` objects served: ``share`` of them, at least
        ``objects`` and at most ``objects_max``."""
        return min(self.objects_max, max(self.objects, math.ceil(self.share * served - 1e-9)))

    @property
    def fitted(self) -> bool:
        return self._index is not None

    def __len__(self) -> int:
        return 0 if self._index is None else int(self._index.ntotal)

    @property
    def nbytes(self) -> int:
        """Bytes the index holds: float16 vectors and int64 keys per template, float32 list centres."""
        if self._index is None:
            return 0
        return len(self) * (2 * VECTOR_DIM + 8) + int(self._index.nlist) * VECTOR_DIM * 4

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

    def _train(self, vectors: np.ndarray) -> None:
        """Create the inverted file, its list centres trained on (a fixed-seed sample of) ``vectors``."""
        import faiss

        dim = vectors.shape[1]
        lists = max(1, min(self.lists, len(vectors) // TRAIN_PER_LIST))
        sample = min(len(vectors), lists * TRAIN_SAMPLE_PER_LIST)
        rows = np.sort(np.random.default_rng(0).choice(len(vectors), sample, replace=False))
        index = faiss.IndexIVFScalarQuantizer(faiss.IndexFlatIP(dim), dim, lists, faiss.ScalarQuantizer.QT_fp16,
                                              faiss.METRIC_INNER_PRODUCT)
        index.cp.seed = 0
        index.train(np.ascontiguousarray(vectors[rows]))
        index.nprobe = min(self.probes, lists)
        self._index = index

    def add(self, objects: list[tuple[str, MaskedDescriptors]], index: BankIndex) -> None:
        """Add these objects' templates (``index`` is the engine's index with them in it: the first time the
        stage switches on, every object of ``index`` is added, and the bases and the lists are fitted on them)."""
        with self._lock:
            vectors = None
            if self._index is None:
                if not self.routes(len(index.objects)):
                    return
                objects = [(entry.object_id, index.masked[slot]) for slot, entry in enumerate(index.objects)]
                self._fit([masked for _, masked in objects])
                vectors = [self.template_vectors(masked) for _, masked in objects]
                self._train(np.concatenate(vectors))
            for k, (object_id, masked) in enumerate(objects):
                self._remove(object_id)
                serial = self._next_serial
                self._next_serial += 1
                keys = (serial << _TEMPLATE_BITS) + np.arange(len(masked), dtype=np.int64)
                assert self._index is not None
                self._index.add_with_ids(vectors[k] if vectors else self.template_vectors(masked), keys)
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
        self._index.remove_ids((serial << _TEMPLATE_BITS) + np.arange(count, dtype=np.int64))

    def route(self, query: np.ndarray, index: BankIndex) -> list[str] | None:
        """The ids of the ``routed_objects`` served objects whose templates lie nearest (H, W, D) ``query``,
        best first; None (every object) while the stage is off for ``index``."""
        if not self.routes(len(index.objects)) or self._index is None:
            return None
        wanted = self.routed_objects(len(index.objects))
        vector = self.query_vector(query.astype(np.float32, copy=False))
        with self._lock:
            _, found = self._index.search(vector[None], wanted * self.candidates_per_object)
            keys = found[0][found[0] >= 0]  # -1: fewer templates in the lists scanned than asked for
            # each object once, in the order of its nearest key (its best): up to 4,096 keys, far fewer objects
            serials = keys >> _TEMPLATE_BITS
            _, first = np.unique(serials, return_index=True)
            owners = [self._object_of_serial.get(int(serial)) for serial in serials[np.sort(first)]]
        picked: list[str] = []
        for owner in owners:
            if owner is not None and owner in index.slot_of:
                picked.append(owner)
                if len(picked) == wanted:
                    break
        return picked or None


def _subset(masked: MaskedDescriptors, templates: np.ndarray) -> MaskedDescriptors:
    """The masked rows of some templates only, as their own ``MaskedDescriptors``."""
    rows = np.concatenate([np.arange(masked.offsets[t], masked.offsets[t + 1]) for t in templates])
    sizes = masked.mask_sizes()[templates]
    return MaskedDescriptors(masked.codes[rows], masked.scales[rows], masked.locations[rows],
                             np.concatenate([[0], np.cumsum(sizes)]), masked.dense_shape)
