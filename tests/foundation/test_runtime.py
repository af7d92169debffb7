"""``service.runtime.latency_gc``: the worker's garbage-collector thresholds, restored afterwards."""

from __future__ import annotations

import gc

import pytest

from service.runtime import GC_THRESHOLDS, latency_gc


def test_thresholds_inside_the_block_and_restored_after_it_even_on_error() -> None:
    before = gc.get_threshold()
    with latency_gc():
        assert gc.get_threshold() == GC_THRESHOLDS
    assert gc.get_threshold() == before
    with pytest.raises(RuntimeError), latency_gc():
        raise RuntimeError("boom")
    assert gc.get_threshold() == before
    # Cycles are still collected inside the block.
    with latency_gc():
        a: list = []
        a.append(a)
        del a
        assert gc.collect() >= 1
