"""The stacked index of every served object's prepared bank (``BankIndex``): one array per stage, each object's
rows a slice, and the 8-bit coarse stage's ONNX Runtime session."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from service.engine.match.descriptors import MaskedDescriptors, PreparedBank
from service.engine.match.quantised_gemv import QuantisedGemv, QuantisedRows
from service.errors import ObjectNotFound

logger = logging.getLogger(__name__)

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
        dense_shape: (P, D) the dense shape of one template (P grid locations of D values).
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
    dense_shape: tuple[int, int] = (0, 0)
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
            self.dense_shape = self.masked[0].dense_shape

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
