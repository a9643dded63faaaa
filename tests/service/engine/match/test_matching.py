"""matching: vectorised score = literal reference, match() ranking, restriction, shortlist, index layout."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.checks import ShapeError
from service.engine.match.matching import (
    COARSE_RANK,
    FINE_STAGE,
    BankIndex,
    MaskedDescriptors,
    cell_means,
    exact_scores,
    l2_normalise,
    match,
    pooled_query_vector,
    pooled_template_vectors,
    prepare_bank,
    principal_directions,
    quantise_per_row,
    quantise_unit_rows,
    score_reference,
    shortlist_rows,
    top_directions,
)
from service.errors import InvalidInput, NoObjects, ObjectNotFound

H, W, D = 6, 6, 8


def random_descriptors(rng, n, h=H, w=W, d=D) -> np.ndarray:
    return l2_normalise(rng.normal(size=(n, h, w, d))).astype(np.float32)


def random_masks(rng, n, h=H, w=W, p=0.6) -> np.ndarray:
    masks = rng.random((n, h, w)) < p
    masks[:, h // 2, w // 2] = True  # never empty unless a test wants it
    return masks


def served_precision(x: np.ndarray) -> np.ndarray:
    """float32 unit rows that the index's int8 rows hold exactly (``quantise_unit_rows`` gives them back
    unchanged): what a bank stores, so what the index scores."""
    codes, scales = quantise_unit_rows(x.reshape(-1, x.shape[-1]))
    return (codes.astype(np.float32) * scales[:, None]).reshape(x.shape)


def make_index(rng, sizes=(("a", 30), ("b", 20), ("c", 25)), d=D, int8_coarse=False):
    banks, raw = [], {}
    for object_id, n in sizes:
        desc, masks = served_precision(random_descriptors(rng, n, d=d)), random_masks(rng, n)
        raw[object_id] = (desc, masks)
        banks.append((object_id, object_id.upper(), prepare_bank(desc, masks)))
    return BankIndex.build(banks, int8_coarse=int8_coarse), raw


def dense_scores(query, desc, masks, threshold=0.2) -> np.ndarray:
    """``exact_scores`` on (H, W, D) / (N, H, W, D) / (N, H, W) arrays: the score of what the index stores."""
    return exact_scores(query.reshape(-1, query.shape[-1]), desc.reshape(len(desc), -1, desc.shape[-1]),
                        masks.reshape(len(masks), -1), threshold)


def pooled_width() -> int:
    """Length of a pooled vector on the H×W×D test grid (cells and dims capped by the grid)."""
    return min(FINE_STAGE.cells, H) * min(FINE_STAGE.cells, W) * min(FINE_STAGE.dim, D)


def all_templates(raw):
    desc = np.concatenate([d for d, _ in raw.values()])
    masks = np.concatenate([m for _, m in raw.values()])
    return desc, masks


# ------------------------------------------------------------------------------------------- l2_normalise


def test_l2_normalise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3, 7))
    x[1, 2] = 0.0
    y = l2_normalise(x)
    norms = np.linalg.norm(y, axis=-1)
    norms_expected = np.ones((5, 3))
    norms_expected[1, 2] = 0.0
    np.testing.assert_allclose(norms, norms_expected, atol=1e-12)
    assert np.all(np.isfinite(y)) and not y[1, 2].any()
    np.testing.assert_allclose(y[0, 0], x[0, 0] / np.linalg.norm(x[0, 0]))
    z = l2_normalise(x, axis=0)
    np.testing.assert_allclose(np.linalg.norm(z, axis=0), 1.0, atol=1e-12)


# ------------------------------------------------------------------------------------------- exact score


@pytest.mark.parametrize("threshold", [-1.0, 0.0, 0.2, 0.5])
def test_exact_scores_equal_reference(threshold):
    rng = np.random.default_rng(1)
    n = 12
    desc = random_descriptors(rng, n)
    masks = random_masks(rng, n)
    masks[3] = False  # empty mask scores 0
    masks[4] = True  # full mask
    query = random_descriptors(rng, 1)[0]
    # make some cosines large so the threshold matters
    desc[5] = l2_normalise(query + 0.3 * rng.normal(size=query.shape)).astype(np.float32)
    fast = exact_scores(query.reshape(-1, D), desc.reshape(n, -1, D), masks.reshape(n, -1), threshold)
    slow = score_reference(query, desc, masks, threshold)
    assert fast.shape == (n,) and fast.dtype == np.float32
    np.testing.assert_allclose(fast, slow, atol=1e-5)
    assert fast[3] == 0.0
    rows = np.array([7, 3, 5, 5, 0])  # scored in place, in this order, repeats allowed
    picked = exact_scores(query.reshape(-1, D), desc.reshape(n, -1, D), masks.reshape(n, -1), threshold, rows)
    assert picked.shape == (5,) and picked.dtype == np.float32
    np.testing.assert_allclose(picked, slow[rows], atol=1e-5)


def test_exact_scores_accepts_float16_descriptors():
    rng = np.random.default_rng(2)
    desc = random_descriptors(rng, 6)
    masks = random_masks(rng, 6)
    query = random_descriptors(rng, 1)[0]
    fast16 = exact_scores(query.reshape(-1, D), desc.astype(np.float16).reshape(6, -1, D), masks.reshape(6, -1), -1.0)
    fast32 = exact_scores(query.reshape(-1, D), desc.reshape(6, -1, D), masks.reshape(6, -1), -1.0)
    np.testing.assert_allclose(fast16, fast32, atol=2e-3)


def test_masked_descriptors_score_like_the_dense_definition():
    """The masked-rows layout gives the dense score of what it stores for any rows, in their order, for all
    templates at once and for empty masks (0)."""
    rng = np.random.default_rng(25)
    n = 40
    desc, masks = served_precision(random_descriptors(rng, n)), random_masks(rng, n)
    masks[5] = False  # an empty mask scores 0, like the dense definition
    masks[6] = True
    flat_desc, flat_masks = desc.reshape(n, -1, D), masks.reshape(n, -1)
    query = random_descriptors(rng, 1)[0].reshape(-1, D)
    masked = MaskedDescriptors.from_dense(flat_desc, flat_masks)
    assert masked.locations.dtype == np.int16 and len(masked) == n
    rows = np.array([7, 5, 39, 0, 7, 6])
    for threshold in (0.2, -1.0):
        dense = exact_scores(query, flat_desc, flat_masks, threshold)
        np.testing.assert_allclose(masked.scores(query, threshold, rows), dense[rows], atol=1e-6)
        np.testing.assert_allclose(masked.scores(query, threshold), dense, atol=1e-6)
    assert masked.scores(query, 0.2, rows)[1] == 0.0
    assert masked.scores(query, 0.2, np.zeros(0, np.int64)).shape == (0,)


def test_int8_rows_are_unit_int8_codes_whatever_they_are_given():
    """Rows are stored as int8 codes with one float32 scale each, the code row scaled to unit length; a
    quantised row quantises to itself (so storing a served bank again loses nothing more)."""
    unit = np.full((2, 3), 1 / np.sqrt(3), np.float32)
    masked = MaskedDescriptors.from_dense(unit[None], np.ones((1, 2), bool))
    assert masked.codes.dtype == np.int8 and masked.codes.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(masked.codes, 127)
    np.testing.assert_allclose(masked.scores(unit, 0.2), [1.0], atol=1e-6)
    rng = np.random.default_rng(31)
    rows = l2_normalise(rng.normal(size=(500, 120))).astype(np.float32)
    codes, scales = quantise_unit_rows(rows)
    restored = codes.astype(np.float32) * scales[:, None]
    np.testing.assert_allclose(np.linalg.norm(restored, axis=1), 1.0, atol=1e-6)
    assert np.abs(codes).max(axis=1).min() == 127
    again_codes, again_scales = quantise_unit_rows(restored)
    np.testing.assert_array_equal(again_codes, codes)
    np.testing.assert_allclose(again_scales, scales, rtol=1e-6)
    zero_codes, zero_scales = quantise_unit_rows(np.zeros((1, 4), np.float32))
    assert not zero_codes.any() and zero_scales[0] == 0


INT8_SCORE_TOLERANCE = 0.01  # |exact score from int8 rows − from the float rows|, at 120-d (docs/scaling.md)


def test_int8_exact_scores_are_close_to_float_scores():
    """At the model's 120 dimensions the int8 rows' score stays within INT8_SCORE_TOLERANCE of the float
    score, thresholded or not, for queries near the templates (the cosines a match is made of)."""
    rng = np.random.default_rng(32)
    n, h, w, d = 60, 14, 14, 120
    desc = random_descriptors(rng, n, h, w, d)
    masks = random_masks(rng, n, h, w, p=0.45)
    masked = MaskedDescriptors.from_dense(desc.reshape(n, -1, d), masks.reshape(n, -1))
    for template in (0, 17, 59):
        query = l2_normalise(desc[template] + rng.normal(scale=0.08, size=(h, w, d))).astype(np.float32)
        for threshold in (0.2, -1.0):
            dense = exact_scores(query.reshape(-1, d), desc.reshape(n, -1, d), masks.reshape(n, -1), threshold)
            quantised = masked.scores(query.reshape(-1, d), threshold)
            assert np.abs(quantised - dense).max() <= INT8_SCORE_TOLERANCE
            assert int(np.argmax(quantised)) == template == int(np.argmax(dense))


def test_masked_locations_widen_past_int16_grids():
    small = MaskedDescriptors.from_dense(np.ones((1, 4, 1), np.float32), np.ones((1, 4), bool))
    large = MaskedDescriptors.from_dense(np.ones((1, 40_000, 1), np.float32), np.ones((1, 40_000), bool))
    assert small.locations.dtype == np.int16 and large.locations.dtype == np.int32
    assert large.locations[-1] == 39_999


def test_masked_scores_with_int32_locations_equal_the_dense_definition():
    """Grids past 32,767 locations store int32 locations: the second compiled kernel signature."""
    rng = np.random.default_rng(26)
    locations, dim = 40_000, 4
    desc = l2_normalise(rng.normal(size=(3, locations, dim))).astype(np.float32)
    masks = rng.random((3, locations)) > 0.5
    query = l2_normalise(rng.normal(size=(locations, dim))).astype(np.float32)
    desc = served_precision(desc)
    masked = MaskedDescriptors.from_dense(desc, masks)
    assert masked.locations.dtype == np.int32
    np.testing.assert_allclose(masked.scores(query, 0.2), exact_scores(query, desc, masks, 0.2), atol=1e-5)
    np.testing.assert_allclose(masked.scores(query, 0.2, np.array([2, 0])),
                               exact_scores(query, desc, masks, 0.2)[[2, 0]], atol=1e-5)


def test_scaled_int8_dots_equal_numpy():
    from service.engine.match.kernels import scaled_int8_dots

    rng = np.random.default_rng(27)
    codes = rng.integers(-127, 128, size=(50, 37), dtype=np.int8)
    scales = rng.random(50).astype(np.float32)
    queries = rng.normal(size=(3, 37)).astype(np.float32)
    rows = np.array([4, 4, 49, 0, 17, 3])
    query_of_row = np.array([0, 2, 1, 1, 0, 2])
    out = np.empty(len(rows), np.float32)
    scaled_int8_dots(codes, scales, rows, query_of_row, queries, out)
    expected = np.einsum("kg,kg->k", codes[rows].astype(np.float64), queries[query_of_row]) * scales[rows]
    np.testing.assert_allclose(out, expected, rtol=1e-5)


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    """numba refuses ``cache=True`` when it finds no writable cache folder (the image's read-only install);
    the kernels are then compiled in memory instead of failing the import."""
    import numba

    from service.engine.match import kernels

    real_njit = numba.njit

    def njit_without_cache_folder(*args, cache=False, **kwargs):
        if cache:
            raise RuntimeError("cannot cache function: no locator available")
        return real_njit(*args, **kwargs)

    monkeypatch.setattr(kernels.numba, "njit", njit_without_cache_folder)

    def twice(x):
        return 2 * x

    assert kernels.compiled("int64(int64)")(twice)(21) == 42


def test_exact_score_semantics_by_hand():
    # 2 locations, D = 2: cosines 1 and 0.1; threshold 0.2 keeps the first only; mask counts both
    query = np.array([[1.0, 0.0], [1.0, 0.0]], np.float32)
    t = np.array([[[1.0, 0.0], [0.1, np.sqrt(1 - 0.01)]]], np.float32)
    np.testing.assert_allclose(exact_scores(query, t, np.array([[True, True]]), 0.2), [0.5], atol=1e-6)
    np.testing.assert_allclose(exact_scores(query, t, np.array([[True, True]]), 0.0), [0.55], atol=1e-6)
    np.testing.assert_allclose(exact_scores(query, t, np.array([[False, True]]), 0.2), [0.0], atol=1e-6)
    np.testing.assert_allclose(exact_scores(query, t, np.array([[True, False]]), 0.2), [1.0], atol=1e-6)


# ----------------------------------------------------------------------------------------------- match


def test_match_exhaustive_equals_reference_argmax_and_top_k_order():
    rng = np.random.default_rng(3)
    index, raw = make_index(rng)
    desc, masks = all_templates(raw)
    query = random_descriptors(rng, 1)[0]
    reference = dense_scores(query, desc, masks)
    # the literal cosine, within what float16 storage moves it (unit vectors rounded: |norm - 1| ≤ 2**-11)
    np.testing.assert_allclose(reference, score_reference(query, desc, masks, 0.2), atol=1e-3)
    best = match(query, index, top_k=1, shortlist=0)
    assert len(best) == 1 and best[0].row == int(np.argmax(reference))
    np.testing.assert_allclose(best[0].score, reference.max(), atol=1e-5)

    top = match(query, index, top_k=10, shortlist=0)
    assert len(top) == 10
    scores = [m.score for m in top]
    assert scores == sorted(scores, reverse=True)
    np.testing.assert_allclose(scores, np.sort(reference)[::-1][:10], atol=1e-5)
    assert [m.row for m in top] == list(np.argsort(-reference, kind="stable")[:10])
    for m in top:
        entry = index.objects[m.object_slot]
        assert entry.start <= m.row < entry.start + entry.count
        assert m.template_index == m.row - entry.start


def test_match_top_k_larger_than_candidates_returns_all():
    rng = np.random.default_rng(4)
    index, raw = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    out = match(query, index, top_k=1000, object_ids=["b"], shortlist=0)
    assert len(out) == 20
    assert sorted(m.template_index for m in out) == list(range(20))


def test_match_object_ids_restriction():
    rng = np.random.default_rng(5)
    index, raw = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    desc_c, masks_c = raw["c"]
    reference_c = dense_scores(query, desc_c, masks_c)
    out = match(query, index, top_k=5, object_ids=["c"], shortlist=0)
    slot_c = [o.object_id for o in index.objects].index("c")
    assert all(m.object_slot == slot_c for m in out)
    assert out[0].template_index == int(np.argmax(reference_c))
    # two objects: every result belongs to one of them
    out = match(query, index, top_k=50, object_ids=["a", "c"], shortlist=0)
    assert len(out) == 50
    assert {index.objects[m.object_slot].object_id for m in out} <= {"a", "c"}


def test_match_unknown_object_id():
    rng = np.random.default_rng(6)
    index, _ = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    with pytest.raises(ObjectNotFound) as info:
        match(query, index, object_ids=["a", "nope"])
    assert "nope" in str(info.value)


def test_match_empty_index():
    index = BankIndex.build([])
    assert len(index) == 0
    with pytest.raises(NoObjects):
        match(np.zeros((H, W, D), np.float32), index)


def test_match_rejects_bad_top_k_and_grid():
    rng = np.random.default_rng(7)
    index, _ = make_index(rng)
    with pytest.raises(InvalidInput):
        match(random_descriptors(rng, 1)[0], index, top_k=0)
    with pytest.raises(InvalidInput):
        match(random_descriptors(rng, 1, h=5)[0], index)
    with pytest.raises(InvalidInput):
        match(random_descriptors(rng, 1, d=4)[0], index)


@pytest.mark.parametrize("planted", [0, 137, 399])
def test_shortlist_finds_planted_match(planted):
    rng = np.random.default_rng(8 + planted)
    n = 400
    desc = random_descriptors(rng, n, d=16)
    masks = random_masks(rng, n)
    index = BankIndex.build([("obj", "Obj", prepare_bank(desc, masks))])
    query = l2_normalise(desc[planted] + 0.25 * rng.normal(size=desc[planted].shape)).astype(np.float32)
    exhaustive = match(query, index, top_k=1, shortlist=0)[0]
    staged = match(query, index, top_k=1, shortlist=64, exact_per_object=8)[0]
    assert exhaustive.row == planted
    assert staged.row == exhaustive.row
    np.testing.assert_allclose(staged.score, exhaustive.score, atol=1e-6)


def test_query_equal_to_template_finds_it():
    rng = np.random.default_rng(9)
    index, raw = make_index(rng, sizes=(("a", 200), ("b", 150)))
    desc_b, _ = raw["b"]
    for shortlist in (0, 8):
        out = match(desc_b[77], index, top_k=3, shortlist=shortlist, exact_per_object=4)
        assert index.objects[out[0].object_slot].object_id == "b"
        assert out[0].template_index == 77
        # |v|² of a unit vector rounded to float16 (relative error ≤ 2**-11 per component)
        np.testing.assert_allclose(out[0].score, 1.0, atol=1e-3)
        assert out[1].score < out[0].score
        restricted = match(desc_b[77], index, top_k=1, object_ids=["b"], shortlist=shortlist, exact_per_object=4)[0]
        assert (restricted.row, restricted.template_index) == (out[0].row, 77)


def test_shortlist_larger_than_candidates_is_exhaustive():
    rng = np.random.default_rng(10)
    index, _ = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    a = match(query, index, top_k=5, shortlist=0)
    b = match(query, index, top_k=5, shortlist=10_000, exact_per_object=10_000)
    assert [m.row for m in a] == [m.row for m in b]


def test_shortlist_keeps_candidates_of_every_object():
    """The cascade is per object: a large object cannot push a small one out of the exact stage."""
    rng = np.random.default_rng(17)
    index, _ = make_index(rng, sizes=(("big", 600), ("mid", 40), ("tiny", 3)))
    query = random_descriptors(rng, 1)[0]
    rows = np.concatenate(shortlist_rows(query, index, [0, 1, 2], shortlist=50, exact_per_object=5))
    per_object = np.bincount(index.template_object[rows], minlength=3)
    assert per_object.tolist() == [5, 5, 3]
    assert len(np.unique(rows)) == len(rows)
    only_mid = np.concatenate(shortlist_rows(query, index, [1], shortlist=50, exact_per_object=5))
    assert set(index.template_object[only_mid]) == {1}


def test_shortlist_equals_the_stage_definitions_for_banks_of_any_size():
    """Per object, the shortlist is what the stages' definitions give: the coarse top ``shortlist`` (or, for a
    bank of at most twice that, every template), then the fine top ``exact_per_object``, best first.
    One bank has more templates than the coarse rank, so its coarse stage is an approximation."""
    rng = np.random.default_rng(23)
    common = random_descriptors(rng, 1, d=32)[0]
    raw, banks = {}, []
    for object_id, n in (("big", 600), ("small", 40), ("mid", 450), ("rank", COARSE_RANK + 60)):
        # descriptors around a shared direction; queries alternate along and against it, so the scores are
        # all above or all below zero (an implementation that confused a missing score with 0 would fail)
        desc = served_precision(l2_normalise(random_descriptors(rng, n, d=32) + 2 * common).astype(np.float32))
        raw[object_id] = (desc, random_masks(rng, n))
        banks.append((object_id, object_id, prepare_bank(*raw[object_id])))
    index = BankIndex.build(banks)
    shortlist, keep = 50, 6
    for trial in range(6):
        query = l2_normalise(random_descriptors(rng, 1, d=32)[0] + 2 * common * (-1) ** trial).astype(np.float32)
        got = shortlist_rows(query, index, [2, 0, 3, 1], shortlist=shortlist, exact_per_object=keep)
        for rows, slot in zip(got, [2, 0, 3, 1]):
            entry = index.objects[slot]
            desc, masks = raw[entry.object_id]
            # the stages' scores from their definitions: the pooled vectors on the object's first COARSE_RANK
            # directions across its templates, then the pooled vectors as int8 codes times a scale per row
            pooled = pooled_template_vectors(desc, masks, FINE_STAGE.cells, index.bases[slot])
            vector = pooled_query_vector(query, FINE_STAGE.cells, index.bases[slot])
            directions = top_directions(pooled, COARSE_RANK)
            coarse = (pooled @ directions) @ (vector @ directions)
            codes, scales = quantise_per_row(pooled)
            fine = (codes.astype(np.float32) * scales[:, None]) @ vector
            candidates = np.argsort(-coarse)[:shortlist] if len(desc) > 2 * shortlist else np.arange(len(desc))
            expected = candidates[np.argsort(-fine[candidates])[:keep]]
            assert rows.tolist() == (entry.start + expected).tolist(), (trial, entry.object_id)


@pytest.mark.parametrize("int8_coarse", [False, True])
def test_cascade_agrees_with_exhaustive_on_planted_matches_across_objects(int8_coarse):
    rng = np.random.default_rng(18)
    index, raw = make_index(rng, sizes=(("a", 300), ("b", 300), ("c", 300)), d=32, int8_coarse=int8_coarse)
    assert (index.coarse_gemv is not None) == int8_coarse
    hits = 0
    for trial in range(20):
        object_id = "abc"[trial % 3]
        planted = int(rng.integers(300))
        desc = raw[object_id][0][planted]
        query = l2_normalise(desc + 0.3 * rng.normal(size=desc.shape)).astype(np.float32)
        exhaustive = match(query, index, top_k=1, shortlist=0)[0]
        staged = match(query, index, top_k=1, shortlist=64, exact_per_object=8)[0]
        assert index.objects[exhaustive.object_slot].object_id == object_id
        hits += staged.row == exhaustive.row
    assert hits == 20


def test_principal_directions_orthonormal_and_deterministic():
    rng = np.random.default_rng(19)
    desc, masks = random_descriptors(rng, 20, d=24), random_masks(rng, 20)
    basis = principal_directions(desc, masks, 16)
    assert basis.shape == (24, 16) and basis.dtype == np.float32
    np.testing.assert_allclose(basis.T @ basis, np.eye(16), atol=1e-5)
    np.testing.assert_array_equal(basis, principal_directions(desc, masks, 16))
    # the first direction captures the most (uncentred) energy of the masked descriptors
    picked = desc[masks]
    energy = np.linalg.norm(picked @ basis, axis=0)
    assert np.all(np.diff(energy) <= 1e-4)
    # a dimension above D is capped at D; too few samples still give a full orthonormal basis
    assert principal_directions(desc, masks, 64).shape == (24, 24)
    few = principal_directions(desc[:1, :1, :1], np.ones((1, 1, 1), bool), 8)
    np.testing.assert_allclose(few.T @ few, np.eye(8), atol=1e-5)


# --------------------------------------------------------------------------------------- index layout


def test_prepare_bank_shapes():
    rng = np.random.default_rng(11)
    desc, masks = served_precision(random_descriptors(rng, 7)), random_masks(rng, 7)
    prepared = prepare_bank(desc, masks)
    masked = prepared.masked
    assert masked.codes.shape == (masks.sum(), D) and masked.codes.dtype == np.int8
    assert masked.codes.flags["C_CONTIGUOUS"] and masked.dense_shape == (H * W, D)
    np.testing.assert_array_equal(masked.mask_sizes(), masks.reshape(7, -1).sum(axis=1))
    # D = 8 caps the projections at 8; the 6x6 grid caps 7x7 cells at 6x6
    assert prepared.basis.shape == (D, min(FINE_STAGE.dim, D))
    assert prepared.fine_codes.shape == (7, pooled_width()) and prepared.fine_codes.dtype == np.int8
    assert prepared.fine_scales.shape == (7,) and prepared.fine_scales.dtype == np.float32
    # 7 templates cap the coarse rank at 7
    assert prepared.coarse_basis.shape == (pooled_width(), 7) and prepared.coarse_basis.dtype == np.float32
    assert prepared.coarse.shape == (7, 7) and prepared.coarse.dtype == np.float32
    first, second = prepared.coarse_chain  # the coarse stage's two products, quantised: (r, G) then (N, r)
    assert (first.rows, first.cols, second.rows, second.cols) == (7, pooled_width(), 7, 7)
    np.testing.assert_allclose(masked.codes * masked.scales[:, None], desc[masks], atol=1e-6)
    # the int8 rows stand for the pooled vectors within half a step
    pooled = pooled_template_vectors(desc.astype(np.float32), masks, FINE_STAGE.cells, prepared.basis)
    restored = prepared.fine_codes.astype(np.float32) * prepared.fine_scales[:, None]
    assert np.all(np.abs(restored - pooled) <= prepared.fine_scales[:, None] / 2 + 1e-7)


def test_prepare_bank_rejects_bad_shapes():
    rng = np.random.default_rng(12)
    desc = random_descriptors(rng, 4)
    with pytest.raises(ShapeError):
        prepare_bank(desc, random_masks(rng, 3))
    with pytest.raises(ShapeError):
        prepare_bank(desc.reshape(4, -1, D), random_masks(rng, 4))


def test_bank_index_build_layout():
    rng = np.random.default_rng(13)
    index, raw = make_index(rng)
    assert len(index) == 75
    assert [len(m) for m in index.masked] == [30, 20, 25] and index.dense_shape == (H * W, D)
    assert index.fine_codes.shape == (75, pooled_width()) and index.fine_scales.shape == (75,)
    # each object's coarse rank is capped by its templates (30, 20, 25); shorter rows are zero-padded
    assert index.coarse.shape == (75, 30)
    assert [b.shape[1] for b in index.coarse_bases] == [30, 20, 25]
    np.testing.assert_array_equal(index.coarse[30:50, 20:], 0.0)
    assert len(index.bases) == 3
    assert [(o.object_id, o.name, o.start, o.count) for o in index.objects] == [
        ("a", "A", 0, 30), ("b", "B", 30, 20), ("c", "C", 50, 25)]
    np.testing.assert_array_equal(index.template_object, np.repeat([0, 1, 2], [30, 20, 25]))
    b_desc, b_masks = raw["b"]
    b_values = np.concatenate([index.template_rows(row)[0] for row in range(30, 50)])
    np.testing.assert_allclose(b_values, b_desc[b_masks], atol=1e-6)
    np.testing.assert_array_equal(index.mask_sizes[30:50], b_masks.reshape(20, -1).sum(axis=1))
    # exact scores of rows of several objects, in any order, are each object's own
    query = random_descriptors(rng, 1)[0].reshape(-1, D)
    rows = np.array([60, 3, 31, 74, 3, 49])
    expected = exact_scores(query, np.concatenate([d for d, _ in raw.values()]).reshape(75, -1, D),
                            np.concatenate([m for _, m in raw.values()]).reshape(75, -1), 0.2)[rows]
    np.testing.assert_allclose(index.exact_scores(query, rows, 0.2), expected, atol=1e-5)
    assert index.exact_scores(query, np.zeros(0, np.int64), 0.2).shape == (0,)
    np.testing.assert_array_equal(index.rows_for(["c", "a"]), np.r_[50:75, 0:30])
    assert index.rows_for(None) is None
    assert index.slots_for(["c", "a", "c"]) == [2, 0]


@pytest.mark.parametrize("int8_coarse", [False, True])
def test_index_rebuilt_from_its_prepared_views_is_the_same(int8_coarse):
    """``BankIndex.prepared`` gives each object's arrays as views into the index (no second copy), and an
    index stacked from them, whole or with an object left out, matches like one stacked from fresh banks."""
    rng = np.random.default_rng(30)
    sizes = (("a", 300), ("b", 40), ("c", 280))
    index, raw = make_index(rng, sizes=sizes, d=16, int8_coarse=int8_coarse)
    views = [index.prepared(slot) for slot in range(3)]
    b = views[1]
    assert len(b.masked) == 40 and b.masked.offsets[0] == 0 and b.masked.dense_shape == index.dense_shape
    assert b.masked is index.masked[1]
    for view, stacked in [(b.fine_codes, index.fine_codes), (b.coarse, index.coarse)]:
        assert np.shares_memory(view, stacked)
    rebuilt = BankIndex.build([(o, o.upper(), v) for (o, _), v in zip(sizes, views)], int8_coarse=int8_coarse)
    np.testing.assert_array_equal(rebuilt.mask_sizes, index.mask_sizes)
    assert all(left is right for left, right in zip(rebuilt.masked, index.masked))
    np.testing.assert_array_equal(rebuilt.coarse, index.coarse)
    fresh = BankIndex.build([(o, o.upper(), prepare_bank(*raw[o])) for o in ("a", "c")], int8_coarse=int8_coarse)
    without_b = BankIndex.build([("a", "A", views[0]), ("c", "C", views[2])], int8_coarse=int8_coarse)
    for _ in range(5):
        query = random_descriptors(rng, 1, d=16)[0]
        for left, right in [(index, rebuilt), (fresh, without_b)]:
            for shortlist in (0, 16):
                got = [(m.row, m.score) for m in match(query, right, top_k=5, shortlist=shortlist, exact_per_object=4)]
                assert got == [(m.row, m.score) for m in match(query, left, top_k=5, shortlist=shortlist,
                                                                exact_per_object=4)]


def test_pooled_score_is_unthresholded_score_when_cells_equal_grid():
    """With one location per cell the pooled vectors' dot product is exactly the score without threshold."""
    rng = np.random.default_rng(15)
    desc, masks = random_descriptors(rng, 10, h=4, w=4), random_masks(rng, 10, h=4, w=4)
    query = random_descriptors(rng, 1, h=4, w=4)[0]
    unthresholded = score_reference(query, desc, masks, -2.0)
    coarse = pooled_template_vectors(desc, masks, cells=4) @ pooled_query_vector(query, cells=4)
    np.testing.assert_allclose(coarse, unthresholded, atol=1e-5)
    # projecting both sides on a full orthonormal basis changes nothing
    basis = principal_directions(desc, masks, D)
    projected = pooled_template_vectors(desc, masks, 4, basis) @ pooled_query_vector(query, 4, basis)
    np.testing.assert_allclose(projected, unthresholded, atol=1e-5)
    np.testing.assert_allclose(cell_means(query, 4).reshape(-1), pooled_query_vector(query, 4))


def test_both_stages_are_the_unthresholded_score_when_cells_equal_grid():
    """With one location per cell and full dimension, the fine stage is the score without threshold up to int8
    rounding, and the coarse stage is it exactly while the object has at most ``COARSE_RANK`` templates (its
    directions then span every pooled vector)."""
    rng = np.random.default_rng(19)
    d = FINE_STAGE.dim
    desc, masks = served_precision(random_descriptors(rng, 12, d=d)), random_masks(rng, 12)
    query = random_descriptors(rng, 1, d=d)[0]
    prepared = prepare_bank(desc, masks)
    unthresholded = score_reference(query, desc, masks, -2.0)
    vector = pooled_query_vector(query, FINE_STAGE.cells, prepared.basis)  # 6x6 grid: one location per cell
    np.testing.assert_allclose(prepared.coarse @ (vector @ prepared.coarse_basis), unthresholded, atol=1e-5)
    fine = (prepared.fine_codes.astype(np.float32) @ vector) * prepared.fine_scales
    np.testing.assert_allclose(fine, unthresholded, atol=0.01)


def test_top_directions_are_orthonormal_ordered_and_deterministic():
    rng = np.random.default_rng(24)
    for n, width, rank in ((200, 40, 16), (15, 40, 16), (10, 40, 64)):  # both Gram sides; rank capped by n
        vectors = (rng.normal(size=(n, width)) * np.linspace(3, 0.1, width)).astype(np.float32)
        directions = top_directions(vectors, rank)
        k = min(rank, n, width)
        assert directions.shape == (width, k) and directions.dtype == np.float32
        np.testing.assert_allclose(directions.T @ directions, np.eye(k), atol=1e-4)
        np.testing.assert_array_equal(directions, top_directions(vectors, rank))
        energy = np.linalg.norm(vectors @ directions, axis=0)
        assert np.all(np.diff(energy) <= 1e-3)
        # no other k directions keep more energy: the best rank-k subspace is the top singular vectors
        top = np.linalg.svd(vectors, compute_uv=False)[:k]
        np.testing.assert_allclose(np.sort(energy)[::-1], top, rtol=1e-3)


def test_pooled_query_vector_is_cell_means():
    rng = np.random.default_rng(16)
    query = rng.normal(size=(5, 7, 3)).astype(np.float32)
    v = pooled_query_vector(query, cells=2).reshape(2, 2, 3)
    # np.array_split: rows [0:3], [3:5]; cols [0:4], [4:7]
    np.testing.assert_allclose(v[0, 0], query[:3, :4].mean(axis=(0, 1)), atol=1e-6)
    np.testing.assert_allclose(v[1, 1], query[3:, 4:].mean(axis=(0, 1)), atol=1e-6)


def test_bad_shortlist_settings_are_refused():
    rng = np.random.default_rng(20)
    index, _ = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    with pytest.raises(InvalidInput):
        match(query, index, shortlist=-1)
    with pytest.raises(InvalidInput):
        match(query, index, exact_per_object=0)
    with pytest.raises(InvalidInput):
        match(query, index, exact_objects=0)
    with pytest.raises(InvalidInput):
        match(query, index, probe=0)


def test_exact_stage_limited_to_the_best_objects_still_finds_the_planted_one():
    rng = np.random.default_rng(21)
    sizes = tuple((f"o{i}", 60) for i in range(12))
    index, raw = make_index(rng, sizes=sizes, d=16)
    for object_id in ("o0", "o7", "o11"):
        desc = raw[object_id][0][13]
        query = l2_normalise(desc + 0.3 * rng.normal(size=desc.shape)).astype(np.float32)
        best = match(query, index, top_k=1, shortlist=32, exact_per_object=8, exact_objects=2)[0]
        assert (index.objects[best.object_slot].object_id, best.template_index) == (object_id, 13)
    # with top_k above what the limited exact stage scores, fewer candidates come back, never an error
    out = match(query, index, top_k=100, shortlist=32, exact_per_object=8, exact_objects=2)
    assert len(out) == 16


def ten_objects_and_ambiguous_queries(seed: int, count: int = 20):
    """An index of 10 objects × 60 templates and ``count`` queries that are very noisy mixes of two objects'
    templates: the fine stage's order is unreliable for them, so which objects the probe keeps decides the answer."""
    rng = np.random.default_rng(seed)
    index, raw = make_index(rng, sizes=tuple((f"o{i}", 60) for i in range(10)), d=16)
    queries = []
    for k in range(count):
        a, b = raw[f"o{k % 10}"][0][k % 60], raw[f"o{(k + 3) % 10}"][0][(k + 7) % 60]
        queries.append(l2_normalise(a + b + 3.0 * rng.normal(size=a.shape)).astype(np.float32))
    return index, queries


def test_a_probe_as_deep_as_the_candidates_keeps_the_best_object_as_scoring_every_object_does():
    index, queries = ten_objects_and_ambiguous_queries(22)
    shallow_missed = 0
    for query in queries:
        everything = match(query, index, top_k=1, shortlist=32, exact_per_object=8, exact_objects=10)[0]
        deep = match(query, index, top_k=1, shortlist=32, exact_per_object=8, exact_objects=1, probe=8)[0]
        assert (deep.row, deep.score) == (everything.row, pytest.approx(everything.score))
        shallow = match(query, index, top_k=1, shortlist=32, exact_per_object=8, exact_objects=1, probe=1)[0]
        assert shallow.score <= everything.score + 1e-6  # it may keep another object, never a better score
        shallow_missed += shallow.row != everything.row
    assert shallow_missed > 0  # the depth matters here, so the equality above is not a given


def test_a_screen_as_deep_as_the_probe_changes_nothing_and_a_shallow_one_never_scores_higher():
    index, queries = ten_objects_and_ambiguous_queries(23)
    shallow_differs = 0
    for query in queries:
        settings = dict(top_k=3, shortlist=32, exact_per_object=8, exact_objects=2, probe=4)
        plain = match(query, index, **settings)
        # the screen keeps 3 of 10 objects on the probe's own depth: the probe would keep 2 of those 3 anyway
        same = match(query, index, screen=(4, 3), **settings)
        assert [(m.row, m.score) for m in same] == [(m.row, pytest.approx(m.score)) for m in plain]
        shallow = match(query, index, screen=(1, 3), **settings)[0]
        assert shallow.score <= plain[0].score + 1e-6
        shallow_differs += shallow.row != plain[0].row
        # keeping every object is no screen at all
        assert match(query, index, screen=(1, 10), **settings)[0].row == plain[0].row
    assert shallow_differs > 0  # the screen's depth matters here, so the equalities above are not a given


def test_a_screen_that_keeps_fewer_objects_than_the_probe_or_scores_none_is_refused():
    rng = np.random.default_rng(24)
    index, _ = make_index(rng)
    query = random_descriptors(rng, 1)[0]
    with pytest.raises(InvalidInput, match="screen"):
        match(query, index, exact_objects=2, screen=(4, 1))
    with pytest.raises(InvalidInput, match="screen"):
        match(query, index, screen=(0, 4))


def test_a_few_objects_coarse_stage_on_8bit_chains_shortlists_as_float32_does():
    rng = np.random.default_rng(25)
    sizes = tuple((f"o{i}", 400) for i in range(8))
    index, raw = make_index(rng, sizes=sizes, d=32)
    overlap = []
    for k in range(8):
        desc = raw[f"o{k}"][0][37 * k]
        query = l2_normalise(desc + 0.3 * rng.normal(size=desc.shape)).astype(np.float32)
        index.few_coarse_8bit = False
        float_rows = shortlist_rows(query, index, [k], 64, 64)[0]
        float_best = match(query, index, top_k=1, object_ids=[f"o{k}"], shortlist=64, exact_per_object=8)[0]
        index.few_coarse_8bit = True
        int8_rows = shortlist_rows(query, index, [k], 64, 64)[0]
        int8_best = match(query, index, top_k=1, object_ids=[f"o{k}"], shortlist=64, exact_per_object=8)[0]
        overlap.append(len(np.intersect1d(float_rows, int8_rows)) / 64)
        assert float_best.template_index == int8_best.template_index == 37 * k
    # 8-bit weights move a few templates across the cut, no more
    assert np.mean(overlap) > 0.9


def test_index_falls_back_to_float32_when_the_8bit_stage_cannot_be_built(monkeypatch):
    import service.engine.match.index as matching_module

    def unavailable(*args, **kwargs):
        raise RuntimeError("no MatMulNBits here")

    monkeypatch.setattr(matching_module, "QuantisedGemv", unavailable)
    rng = np.random.default_rng(22)
    index, raw = make_index(rng, sizes=(("a", 300), ("b", 300)), d=32, int8_coarse=True)
    assert index.coarse_gemv is None and index.coarse.shape == (600, COARSE_RANK)
    desc = raw["b"][0][41]
    assert match(desc, index, top_k=1, shortlist=64, exact_per_object=8)[0].row == 300 + 41
