"""The background writer of queued vector-index copies: when it runs, what it drains, and failures."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from service.store.indexer import EmbeddingIndexer


class _Queue:
    """A stand-in store: ``index_embeddings`` takes up to ``limit`` of ``pending`` and records each call."""

    def __init__(self, pending: int = 0, fail: int = 0) -> None:
        self.pending, self.fail = pending, fail
        self.calls: list[tuple[str, int]] = []
        self.called = threading.Event()

    def add(self, n: int) -> None:
        self.pending += n

    def index_embeddings(self, map_id: str, limit: int) -> int:
        self.calls.append((map_id, limit))
        self.called.set()
        if self.fail:
            self.fail -= 1
            raise ConnectionError("server went away")
        n = min(self.pending, limit)
        self.pending -= n
        return n


def _wait(cond: Any, timeout_s: float = 5.0) -> None:
    t = time.monotonic()
    while not cond():
        if time.monotonic() - t > timeout_s:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


def test_drains_what_an_earlier_run_left_queued_at_start_and_everything_on_close() -> None:
    q = _Queue(pending=2500)
    ix = EmbeddingIndexer(q, "m", batch=10, max_lag_s=0.05, limit=1000)
    _wait(lambda: q.pending == 0)
    assert [n for _, n in ix.passes] == [1000, 1000, 500]  # transactions of `limit`, until one is short
    assert q.calls == [("m", 1000)] * 3
    q.add(7)
    ix.queued(7)  # below the batch: written within max_lag_s, or by close at the latest
    ix.close()
    assert q.pending == 0 and ix.indexed == 2507 and ix.errors == 0
    assert ix.close() == 0  # closing twice does nothing


def test_a_full_batch_wakes_it_before_the_lag() -> None:
    q = _Queue()
    ix = EmbeddingIndexer(q, "m", batch=5, max_lag_s=30.0)
    try:
        q.add(3)
        ix.queued(3)
        time.sleep(0.1)
        assert q.calls == []  # neither a batch nor max_lag_s (30 s) yet
        q.add(2)
        ix.queued(2)
        assert q.called.wait(5.0)
        _wait(lambda: q.pending == 0)
        assert ix.indexed == 5
    finally:
        ix.close()


def test_a_failed_pass_is_counted_and_retried_and_close_never_raises() -> None:
    q = _Queue(pending=4, fail=1)
    ix = EmbeddingIndexer(q, "m", batch=1, max_lag_s=0.05)
    _wait(lambda: q.pending == 0)
    assert ix.errors == 1 and ix.indexed == 4
    q.fail = 5
    q.add(1)
    ix.queued(1)
    assert ix.close() == 0  # the failure is logged; the object stays queued in the graph for the next run
    assert q.pending == 1 and ix.errors >= 2


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="batch and limit must be >= 1"):
        EmbeddingIndexer(_Queue(), "m", batch=0)
    with pytest.raises(ValueError, match="max_lag_s > 0"):
        EmbeddingIndexer(_Queue(), "m", max_lag_s=0)
