"""matching: vectorised score = literal reference, match() ranking, restriction, shortlist, index layout."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.checks import ShapeError
from service.engine.matching import (
    COARSE_STAGE,
    FINE_STAGE,
    BankIndex,
    cell_means,
    coarse_query_vector,
    coarse_template_vectors,
    exact_scores,
    l2_normalise,
    match,
    prepare_bank,
    principal_directions,
    score_reference,
    shortlist_rows,
)
from service.errors import InvalidInput, NoObjects, ObjectNotFound

H, W, D = 6, 6, 8


def random_descriptors(rng, n, h=H, w=W, d=D) -> np.ndarray:
    return l2_normalise(rng.normal(size=(n, h, w, d))).astype(np.float32)


def random_masks(rng, n, h=H, w=W, p=0.6) -> np.ndarray:
    masks = rng.random((n, h, w)) < p
    masks[:, h // 2, w // 2] = True  # never empty unless a test wants it
    return masks


def make_index(rng, sizes=(("a", 30), ("b", 20), ("c", 25)), d=D, int4_coarse=False):
    banks, raw = [], {}
    for object_id, n in sizes:
        desc, masks = random_descriptors(rng, n, d=d), random_masks(rng, n)
        raw[object_id] = (desc, masks)
        banks.append((object_id, object_id.upper(), prepare_bank(desc, masks)))
    return BankIndex.build(banks, int4_coarse=int4_coarse), raw


def stage_width(stage) -> int:
    """Length of a pre-stage vector on the H×W×D test grid (cells and dims capped by the grid)."""
    return min(stage.cells, H) * min(stage.cells, W) * min(stage.dim, D)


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
    reference = score_reference(query, desc, masks, 0.2)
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
    reference_c = score_reference(query, desc_c, masks_c, 0.2)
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
        np.testing.assert_allclose(out[0].score, 1.0, atol=1e-5)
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
    bank of at most twice that, every template), then the fine top ``exact_per_object``, best first."""
    rng = np.random.default_rng(23)
    common = random_descriptors(rng, 1, d=32)[0]
    raw, banks = {}, []
    for object_id, n in (("big", 600), ("small", 40), ("mid", 450)):
        # descriptors around a shared direction; queries alternate along and against it, so the scores are
        # all above or all below zero (an implementation that confused a missing score with 0 would fail)
        desc = l2_normalise(random_descriptors(rng, n, d=32) + 2 * common).astype(np.float32)
        raw[object_id] = (desc, random_masks(rng, n))
        banks.append((object_id, object_id, prepare_bank(*raw[object_id])))
    index = BankIndex.build(banks)
    shortlist, keep = 50, 6
    for trial in range(6):
        query = l2_normalise(random_descriptors(rng, 1, d=32)[0] + 2 * common * (-1) ** trial).astype(np.float32)
        got = shortlist_rows(query, index, [2, 0, 1], shortlist=shortlist, exact_per_object=keep)
        for rows, slot in zip(got, [2, 0, 1]):
            entry = index.objects[slot]
            desc, masks = raw[entry.object_id]
            basis = index.bases[slot]
            # the stages' scores from their definitions: pooled cells on the first 16 / all 32 directions
            pooled = coarse_template_vectors(desc, masks, FINE_STAGE.cells, basis).reshape(len(desc), -1, 32)
            cells = coarse_query_vector(query, FINE_STAGE.cells, basis).reshape(-1, 32)
            coarse = np.einsum("ncd,cd->n", pooled[..., :COARSE_STAGE.dim], cells[:, :COARSE_STAGE.dim])
            fine = np.einsum("ncd,cd->n", pooled, cells)
            candidates = np.argsort(-coarse)[:shortlist] if len(desc) > 2 * shortlist else np.arange(len(desc))
            expected = candidates[np.argsort(-fine[candidates])[:keep]]
            assert rows.tolist() == (entry.start + expected).tolist(), (trial, entry.object_id)


@pytest.mark.parametrize("int4_coarse", [False, True])
def test_cascade_agrees_with_exhaustive_on_planted_matches_across_objects(int4_coarse):
    rng = np.random.default_rng(18)
    index, raw = make_index(rng, sizes=(("a", 300), ("b", 300), ("c", 300)), d=32, int4_coarse=int4_coarse)
    assert (index.coarse_gemv is not None) == int4_coarse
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
    desc, masks = random_descriptors(rng, 7).astype(np.float16), random_masks(rng, 7)
    prepared = prepare_bank(desc, masks)
    assert prepared.descriptors.shape == (7, H * W, D) and prepared.descriptors.dtype == np.float32
    assert prepared.descriptors.flags["C_CONTIGUOUS"]
    assert prepared.masks.shape == (7, H * W) and prepared.masks.dtype == bool
    # D = 8 caps the projections at 8; the 6x6 grid caps 7x7 cells at 6x6
    assert prepared.basis.shape == (D, min(FINE_STAGE.dim, D))
    assert prepared.coarse.shape == (7, stage_width(COARSE_STAGE)) and prepared.coarse.dtype == np.float32
    extra = min(FINE_STAGE.cells, H) * min(FINE_STAGE.cells, W) * (min(FINE_STAGE.dim, D) - min(COARSE_STAGE.dim, D))
    assert prepared.fine_extra.shape == (7, extra) and prepared.fine_extra.dtype == np.float32
    assert (prepared.coarse_int4.rows, prepared.coarse_int4.cols) == prepared.coarse.shape
    np.testing.assert_array_equal(prepared.descriptors, desc.astype(np.float32).reshape(7, -1, D))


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
    assert index.descriptors.shape == (75, H * W, D)
    assert index.masks.shape == (75, H * W)
    assert index.coarse.shape == (75, stage_width(COARSE_STAGE))
    assert index.fine_extra.shape == (75, 0)  # D = 8: the coarse stage already has every direction
    assert len(index.bases) == 3
    assert [(o.object_id, o.name, o.start, o.count) for o in index.objects] == [
        ("a", "A", 0, 30), ("b", "B", 30, 20), ("c", "C", 50, 25)]
    np.testing.assert_array_equal(index.template_object, np.repeat([0, 1, 2], [30, 20, 25]))
    np.testing.assert_array_equal(index.descriptors[30:50], raw["b"][0].reshape(20, -1, D))
    np.testing.assert_array_equal(index.rows_for(["c", "a"]), np.r_[50:75, 0:30])
    assert index.rows_for(None) is None
    assert index.slots_for(["c", "a", "c"]) == [2, 0]


def test_coarse_stage_is_unthresholded_score_when_cells_equal_grid():
    """With one location per cell the stage-1 dot product is exactly the score without threshold."""
    rng = np.random.default_rng(15)
    desc, masks = random_descriptors(rng, 10, h=4, w=4), random_masks(rng, 10, h=4, w=4)
    query = random_descriptors(rng, 1, h=4, w=4)[0]
    unthresholded = score_reference(query, desc, masks, -2.0)
    coarse = coarse_template_vectors(desc, masks, cells=4) @ coarse_query_vector(query, cells=4)
    np.testing.assert_allclose(coarse, unthresholded, atol=1e-5)
    # projecting both sides on a full orthonormal basis changes nothing
    basis = principal_directions(desc, masks, D)
    projected = coarse_template_vectors(desc, masks, 4, basis) @ coarse_query_vector(query, 4, basis)
    np.testing.assert_allclose(projected, unthresholded, atol=1e-5)
    np.testing.assert_allclose(cell_means(query, 4).reshape(-1), coarse_query_vector(query, 4))


def test_fine_stage_is_coarse_plus_extra_and_unthresholded_score_when_cells_equal_grid():
    """The fine stage gathers only the directions past the coarse ones; together they are the full score."""
    rng = np.random.default_rng(19)
    d = FINE_STAGE.dim
    desc, masks = random_descriptors(rng, 12, d=d), random_masks(rng, 12)
    query = random_descriptors(rng, 1, d=d)[0]
    prepared = prepare_bank(desc, masks)
    projected = cell_means(query, FINE_STAGE.cells).reshape(-1, d) @ prepared.basis  # 6x6 grid: one location per cell
    split = COARSE_STAGE.dim
    fine = prepared.coarse @ projected[:, :split].ravel() + prepared.fine_extra @ projected[:, split:].ravel()
    np.testing.assert_allclose(fine, score_reference(query, desc, masks, -2.0), atol=1e-5)


def test_coarse_query_vector_is_cell_means():
    rng = np.random.default_rng(16)
    query = rng.normal(size=(5, 7, 3)).astype(np.float32)
    v = coarse_query_vector(query, cells=2).reshape(2, 2, 3)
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


def test_index_falls_back_to_float32_when_the_4bit_stage_cannot_be_built(monkeypatch):
    import service.engine.matching as matching_module

    def unavailable(*args, **kwargs):
        raise RuntimeError("no MatMulNBits here")

    monkeypatch.setattr(matching_module, "Int4Gemv", unavailable)
    rng = np.random.default_rng(22)
    index, raw = make_index(rng, sizes=(("a", 300), ("b", 300)), d=32, int4_coarse=True)
    assert index.coarse_gemv is None and index.coarse.shape == (600, 6 * 6 * COARSE_STAGE.dim)
    desc = raw["b"][0][41]
    assert match(desc, index, top_k=1, shortlist=64, exact_per_object=8)[0].row == 300 + 41
