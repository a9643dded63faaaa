"""routing: the cross-object first stage switches on past 2 x objects, finds the query's object among many,
follows additions and removals, and hands the cascade objects whose best template is the exhaustive best."""

from __future__ import annotations

import numpy as np
import pytest

from service.config import Settings
from service.engine.match.matching import BankIndex, l2_normalise, match, prepare_bank
from service.engine.match.routing import ObjectRouter

H, W, D = 14, 14, 24


def object_bank(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """An object's templates: descriptors around the object's own few directions (so objects differ, as real
    ones do), masks covering the middle of the grid."""
    centres = l2_normalise(rng.normal(size=(4, D)))
    weights = rng.random((n, H, W, 4))
    desc = l2_normalise(weights @ centres + 0.6 * rng.normal(size=(n, H, W, D))).astype(np.float32)
    masks = np.zeros((n, H, W), bool)
    masks[:, 3:11, 3:11] = rng.random((n, 8, 8)) < 0.8
    return desc, masks


def build(rng, count: int, n: int = 60):
    raw = {f"o{i:03d}": object_bank(rng, n) for i in range(count)}
    entries = [(object_id, object_id, prepare_bank(*raw[object_id])) for object_id in raw]
    return BankIndex.build(entries), raw


@pytest.fixture(scope="module")
def served():
    """20 objects of 60 templates (prepared once: the pre-stages' directions are the slow part)."""
    return build(np.random.default_rng(1), 20)


def query_near(rng, desc: np.ndarray, template: int) -> np.ndarray:
    return l2_normalise(desc[template] + 0.3 * rng.normal(size=(H, W, D))).astype(np.float32)


def test_off_until_more_than_twice_its_objects_are_served():
    rng = np.random.default_rng(0)
    index, raw = build(rng, 12, n=20)
    router = ObjectRouter(objects=6, candidates_per_object=11, grid=(H, W))
    router.add([(o.object_id, index.masked[slot]) for slot, o in enumerate(index.objects)], index)
    assert not router.routes(12) and router.routes(13) and not router.fitted
    assert router.route(query_near(rng, raw["o000"][0], 0), index) is None
    assert not ObjectRouter(objects=0, candidates_per_object=64, grid=(H, W)).routes(10_000)
    assert Settings().route_objects > 0  # on by default, past 2 x route_objects objects


def test_routes_each_query_to_its_object_and_the_cascade_then_finds_the_exhaustive_best(served):
    rng = np.random.default_rng(1)
    index, raw = served
    router = ObjectRouter(objects=4, candidates_per_object=16, grid=(H, W))
    router.add([], index)  # switching on adds every object of the index
    assert router.fitted and len(router) == len(index)
    found = 0
    for _trial in range(20):
        object_id = f"o{rng.integers(20):03d}"
        desc, _ = raw[object_id]
        query = query_near(rng, desc, int(rng.integers(len(desc))))
        routed = router.route(query, index)
        assert routed is not None and 1 <= len(routed) <= 4 and len(set(routed)) == len(routed)
        exhaustive = match(query, index, shortlist=0)[0]
        cascade = match(query, index, object_ids=routed)[0]
        found += cascade.row == exhaustive.row
        assert index.objects[exhaustive.object_slot].object_id == object_id  # the planted object wins
    assert found >= 19  # the per-object cascade itself misses now and then; the routing must not add to it


def test_follows_additions_and_removals(served):
    rng = np.random.default_rng(2)
    index, raw = served
    router = ObjectRouter(objects=2, candidates_per_object=16, grid=(H, W))
    router.add([], index)
    desc, _ = raw["o005"]
    query = query_near(rng, desc, 3)
    assert router.route(query, index)[0] == "o005"
    router.remove("o005")
    assert len(router) == 19 * 60
    assert "o005" not in (router.route(query, index) or [])
    # an object the index no longer serves is never routed to, even if the graph still holds it
    router.add([("o005", index.masked[5])], index)
    smaller = BankIndex.build([(o.object_id, o.name, index.prepared(slot)) for slot, o in enumerate(index.objects)
                               if o.object_id != "o005"])
    routed = router.route(query, smaller)  # None (every object) where all it found are gone
    assert routed is None or "o005" not in routed
    assert router.route(query, index)[0] == "o005"
    # re-adding an object replaces its templates rather than doubling them
    router.add([("o005", index.masked[5])], index)
    assert len(router) == 20 * 60


def test_query_vector_matches_template_vector_for_the_same_descriptors(served):
    """A query whose descriptors equal a template's on its mask and are zero elsewhere scores that template's
    global vector against itself up to the mask's share: the two projections are the same map."""
    index, raw = served
    router = ObjectRouter(objects=2, candidates_per_object=16, grid=(H, W))
    router.add([], index)
    desc, masks = raw["o001"]
    vectors = router.template_vectors(index.masked[1])
    served = np.zeros_like(desc[7])
    rows, locations = index.template_rows(index.objects[1].start + 7)
    served.reshape(-1, D)[locations] = rows
    query = router.query_vector(served)
    cell_share = (H // 7) * (W // 7)  # locations per cell: cell means divide by it, the template by |M|
    expected = vectors[7] * masks[7].sum() / cell_share
    np.testing.assert_allclose(query, expected, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("objects", [1, 3])
def test_route_returns_at_most_its_objects(served, objects):
    rng = np.random.default_rng(4)
    index, raw = served
    router = ObjectRouter(objects=objects, candidates_per_object=200 // objects, grid=(H, W))
    router.add([], index)
    routed = router.route(query_near(rng, raw["o000"][0], 0), index)
    assert routed is not None and len(routed) == objects


def test_more_objects_served_pass_more_on_up_to_the_cap(served):
    """``share`` of the objects served are passed on, at least ``objects`` and at most ``objects_max``; the
    defaults pass on 16 objects up to 250 served, 64 from 1,000."""
    router = ObjectRouter(objects=16, candidates_per_object=64, grid=(H, W), objects_max=64, share=0.064)
    assert [router.routed_objects(n) for n in (33, 250, 251, 500, 1_000, 5_000)] == [16, 16, 17, 32, 64, 64]
    settings = Settings()
    default = ObjectRouter(settings.route_objects, settings.route_candidates_per_object, (H, W),
                           objects_max=settings.route_objects_max, share=settings.route_share)
    assert default.routed_objects(100) == 16 and default.routed_objects(1_000) == 64
    rng = np.random.default_rng(6)
    index, raw = served  # 20 objects: 0.2 of them are 4, within [2, 5]
    router = ObjectRouter(objects=2, candidates_per_object=50, grid=(H, W), objects_max=5, share=0.2)
    router.add([], index)
    routed = router.route(query_near(rng, raw["o003"][0], 0), index)
    assert routed is not None and len(routed) == 4 and routed[0] == "o003"


def test_scanning_every_list_routes_as_the_exhaustive_ranking_of_the_same_vectors(served):
    """With every inverted list scanned the index is exact (up to its float16 storage): the objects routed
    are those of the ``candidates`` templates whose global vectors score highest, in that order; with fewer
    lists scanned the query's own object is still found."""
    rng = np.random.default_rng(5)
    index, raw = served
    exact = ObjectRouter(objects=3, candidates_per_object=21, grid=(H, W), lists=8, probes=8)
    exact.add([], index)
    vectors = np.concatenate([exact.template_vectors(index.masked[slot]) for slot in range(len(index.objects))])
    vectors = vectors.astype(np.float16).astype(np.float32)
    owner = np.repeat([o.object_id for o in index.objects], [o.count for o in index.objects])
    approximate = ObjectRouter(objects=3, candidates_per_object=21, grid=(H, W), lists=8, probes=2)
    approximate.add([], index)
    for _trial in range(10):
        object_id = f"o{rng.integers(20):03d}"
        query = query_near(rng, raw[object_id][0], int(rng.integers(60)))
        ranked = np.argsort(-(vectors @ exact.query_vector(query)), kind="stable")[:64]
        assert exact.route(query, index) == list(dict.fromkeys(owner[ranked]))[:3]
        assert approximate.route(query, index)[0] == object_id
