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

The code: ``descriptors.py`` (pooled vectors, the exact score, masked rows, a prepared bank), ``index.py`` (the
stacked index), ``cascade.py`` (the stages and the best matches); this module names what they offer together.
"""

from __future__ import annotations

from service.engine.match.cascade import (  # noqa: F401
    DEFAULT_THRESHOLD,
    PROBE,
    Match,
    ScoredTemplates,
    match,
    score_templates,
    shortlist_rows,
    top_matches,
)
from service.engine.match.descriptors import (  # noqa: F401
    BASIS_SAMPLE,
    COARSE_RANK,
    FINE_STAGE,
    MaskedDescriptors,
    PreparedBank,
    StageShape,
    cell_means,
    exact_scores,
    l2_normalise,
    pool_cells,
    pooled_query_vector,
    pooled_template_vectors,
    prepare_bank,
    prepare_masked,
    principal_directions,
    quantise_per_row,
    quantise_unit_rows,
    score_reference,
    top_directions,
)
from service.engine.match.index import (  # noqa: F401
    BankIndex,
    ObjectEntry,
)
