"""prefetch_next: bank building computes the next view's crops while the current one is embedded."""

from __future__ import annotations

import threading

import pytest

from service.pipeline import prefetch_next


def test_items_come_in_order_and_all():
    assert list(prefetch_next(iter(range(7)))) == list(range(7))
    assert list(prefetch_next(iter([]))) == []


def test_the_next_item_is_computed_while_the_consumer_holds_the_current_one():
    second_started = threading.Event()

    def items():
        yield 0
        second_started.set()
        yield 1

    stream = prefetch_next(items())
    assert next(stream) == 0
    # a plain generator would not start item 1 before the consumer asks for it: this would time out
    assert second_started.wait(timeout=5)
    assert list(stream) == [1]


def test_an_error_computing_an_item_is_raised_at_that_item():
    def items():
        yield "view 0"
        raise ValueError("view 1 rendered an empty silhouette")

    stream = prefetch_next(items())
    assert next(stream) == "view 0"
    with pytest.raises(ValueError, match="empty silhouette"):
        next(stream)


def test_a_consumer_that_stops_early_does_not_hang():
    produced = []

    def items():
        for i in range(100):
            produced.append(i)
            yield i

    stream = prefetch_next(items())
    assert next(stream) == 0
    stream.close()  # what an embedding error does to the loop in build_bank
    assert len(produced) <= 2  # the current item and at most the one prefetched
