"""mapped: file regions as arrays, copy-on-write, and the read-ahead advice for the rows a query reads next."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.engine.match import matching
from service.engine.match.mapped import map_region, mapping_of, physical_memory_bytes, will_need


def test_a_mapped_region_reads_the_file_and_writes_never_reach_it(tmp_path: Path):
    values = np.arange(5000, dtype=np.int16)
    path = tmp_path / "rows.bin"
    path.write_bytes(b"header!" + values.tobytes())
    mapped = map_region(path, 7, np.int16, (50, 100))  # an offset off the allocation granularity
    assert np.array_equal(mapped.ravel(), values) and mapped.flags.writeable
    mapped[0, 0] = -1
    assert path.read_bytes()[7:9] == values[:1].tobytes()
    region, offset = mapping_of(mapped[3:])
    assert bytes(region[offset:offset + 2]) == values[300:301].tobytes()
    assert mapping_of(values) is None and mapping_of(values.reshape(50, 100)[1:]) is None


class RecordingRegion:
    def __init__(self) -> None:
        self.calls: list[tuple[int, int, int]] = []

    def madvise(self, option: int, start: int, length: int) -> None:
        self.calls.append((option, start, length))


def test_will_need_advises_whole_pages_and_merges_the_ranges_that_touch(monkeypatch):
    monkeypatch.setattr("mmap.PAGESIZE", 100)
    region = RecordingRegion()
    # with the offset of 30: bytes [70, 130) span pages 0-1, [150, 160) and [180, 200) (which ends where page 2
    # begins) lie on page 1, [420, 430) alone on page 4, and the empty range asks for nothing
    will_need((region, 30), np.array([390, 40, 120, 150, 500]), np.array([400, 100, 130, 170, 500]))
    assert [(start, length) for _, start, length in region.calls] == [(0, 200), (400, 100)]
    will_need((region, 0), np.array([5]), np.array([5]))
    assert len(region.calls) == 2


def test_the_exact_stage_advises_every_object_s_rows_before_it_scores_any(monkeypatch):
    rng = np.random.default_rng(0)
    banks = []
    for k in range(3):
        descriptors = rng.standard_normal((6, 4, 4, 8)).astype(np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=-1, keepdims=True)
        banks.append((f"o{k}", f"o{k}", matching.prepare_bank(descriptors, rng.random((6, 4, 4)) < 0.6)))
    index = matching.BankIndex.build(banks)
    index.read_ahead = True
    events: list[tuple[str, list[int]]] = []
    real_scores = matching.MaskedDescriptors.scores
    monkeypatch.setattr(matching.MaskedDescriptors, "will_read",
                        lambda self, templates: events.append(("advise", sorted(templates.tolist()))))
    monkeypatch.setattr(matching.MaskedDescriptors, "scores",
                        lambda self, *a, **k: events.append(("score", [])) or real_scores(self, *a, **k))
    query = rng.standard_normal((16, 8)).astype(np.float32)
    index.exact_scores(query / np.linalg.norm(query, axis=1, keepdims=True), np.array([13, 1, 7, 2, 16]), 0.2)
    assert events[:3] == [("advise", [1, 2]), ("advise", [1]), ("advise", [1, 4])]  # objects 0, 1, 2
    assert [kind for kind, _ in events[3:]] == ["score"] * 3
    events.clear()
    index.read_ahead = False  # the engine's choice where the rows fit in the page cache: no advice
    index.exact_scores(query / np.linalg.norm(query, axis=1, keepdims=True), np.array([13, 1]), 0.2)
    assert [kind for kind, _ in events] == ["score"] * 2


def test_physical_memory_is_the_cgroup_limit_where_lower(tmp_path: Path):
    machine = physical_memory_bytes(tmp_path / "absent")
    assert machine > 0
    limit = tmp_path / "memory.max"
    limit.write_text("1048576\n")
    assert physical_memory_bytes(limit) == 1048576
    limit.write_text("max\n")
    assert physical_memory_bytes(limit) == machine
