"""The matching cascade over a ``BankIndex``: coarse → fine → exact per object (``matching``'s docstring
describes it), the probe that picks the objects scored fully, and the best matches."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from service.config import Settings
from service.engine.match.descriptors import FINE_STAGE, cell_means
from service.engine.match.index import BankIndex
from service.engine.match.kernels import blockwise_uint8_gemv, scaled_int8_dots
from service.engine.match.quantised_gemv import QuantisedRows
from service.errors import InvalidInput, NoObjects

logger = logging.getLogger(__name__)

# The defaults of a direct call are the settings' (match_threshold: the paper's τ, method-spec §4; exact_probe).
DEFAULT_THRESHOLD = Settings.model_fields["match_threshold"].default
PROBE = Settings.model_fields["exact_probe"].default
SHORTLIST = Settings.model_fields["shortlist"].default
EXACT_PER_OBJECT = Settings.model_fields["exact_per_object"].default
EXACT_OBJECTS = Settings.model_fields["exact_objects"].default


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
    shortlist: int = SHORTLIST,
    exact_per_object: int = EXACT_PER_OBJECT,
    exact_objects: int = EXACT_OBJECTS,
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
    if index.dense_shape != (height * width, dim):
        raise InvalidInput(f"query grid {query.shape} does not match the banks' templates {index.dense_shape}")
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
    shortlist: int = SHORTLIST,
    exact_per_object: int = EXACT_PER_OBJECT,
    exact_objects: int = EXACT_OBJECTS,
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
