"""Writes the vector index's copies of the embeddings that frame commits queued, off the commit path.

A frame commit queues each object whose indexed copy is missing or has drifted (``:IndexPending``) instead of
writing it: an HNSW insert inside the commit was its largest part (about 5 ms of a 30 ms commit at 10 new
objects a frame, and more at p95). ``EmbeddingIndexer`` runs ``MapStore.index_embeddings`` on one background
thread once ``batch`` objects are queued or ``max_lag_s`` after the first one, so the worker's next frame does
not wait for it, and once more on ``close``. Text queries score queued objects exactly meanwhile, so the lag
changes no answer. A failed pass (Neo4j away) is logged and retried at the next wake; the objects stay queued
in the graph, so even a killed worker loses nothing: the next indexer on the map writes them.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

log = logging.getLogger(__name__)


class QueueWriter(Protocol):
    """What the indexer needs of the store: ``MapStore.index_embeddings``."""

    def index_embeddings(self, map_id: str, limit: int = 1000) -> int: ...


def index_queued(
    store: QueueWriter, map_id: str, limit: int = 1000, passes: list[tuple[float, int]] | None = None
) -> int:
    """Write all of a map's queued vector-index copies, ``limit`` objects per transaction; returns how many.

    ``passes`` gets (milliseconds, objects written) of each transaction.
    """
    written = 0
    while True:
        t = time.perf_counter()
        n = store.index_embeddings(map_id, limit)
        if passes is not None:
            passes.append(((time.perf_counter() - t) * 1e3, n))
        written += n
        if n < limit:
            return written


class EmbeddingIndexer:
    """A background writer of one map's queued vector-index copies (``MapStore.index_embeddings``).

    Args:
        store: a ``MapStore`` (its driver is thread-safe; each pass opens its own session).
        map_id: the map whose queue this drains.
        batch: wake as soon as commits report this many queued objects.
        max_lag_s: otherwise drain at most this long after the first queued object (and once at start, for
            what an earlier run left queued).
        limit: objects per transaction.
    """

    def __init__(
        self, store: QueueWriter, map_id: str, *, batch: int = 32, max_lag_s: float = 1.0, limit: int = 1000
    ) -> None:
        if batch < 1 or limit < 1 or not max_lag_s > 0:
            raise ValueError(
                f"batch and limit must be >= 1 and max_lag_s > 0, got {batch}, {limit}, {max_lag_s}"
            )
        self._store = store
        self.map_id = map_id
        self.batch = batch
        self.max_lag_s = max_lag_s
        self.limit = limit
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._queued = 1  # unknown at start: an earlier run may have left objects queued, so drain once
        self._closed = False
        self.passes: list[tuple[float, int]] = []
        """(milliseconds, objects written) of every transaction so far."""
        self.errors = 0
        """Passes that failed (logged; their objects stay queued and are retried)."""
        self._thread = threading.Thread(target=self._run, name=f"ssg-indexer-{map_id}", daemon=True)
        self._thread.start()

    def queued(self, n: int) -> None:
        """Note that a commit queued ``n`` objects (``CommitResult.embeddings_queued``)."""
        if n <= 0:
            return
        with self._lock:
            self._queued += n
            if self._queued >= self.batch:
                self._wake.set()

    @property
    def indexed(self) -> int:
        """Objects written so far (an object queued twice before a pass counts once)."""
        return sum(n for _, n in self.passes)

    def close(self) -> int:
        """Stop the thread and drain what is still queued, in this thread; returns the objects it wrote.

        A failure is logged, not raised: the objects stay queued (text queries still find them) and the next
        indexer on the map writes them.
        """
        if self._closed:
            return 0
        self._closed = True
        self._wake.set()
        self._thread.join()
        with self._lock:
            self._queued = max(self._queued, 1)  # a commit may have raced the thread's last pass
        return self._drain()

    def __enter__(self) -> EmbeddingIndexer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while True:
            self._wake.wait(self.max_lag_s)
            self._wake.clear()
            if self._closed:
                return
            self._drain()

    def _drain(self) -> int:
        with self._lock:
            if self._queued == 0:
                return 0
            self._queued = 0
        n_passes = len(self.passes)
        try:
            return index_queued(self._store, self.map_id, self.limit, self.passes)
        except Exception as exc:  # any failure leaves the queue in the graph, for the next pass
            self.errors += 1
            with self._lock:
                self._queued = max(self._queued, 1)
            log.warning(
                "map %s: writing queued vector-index copies failed, retrying later: %s", self.map_id, exc
            )
            return sum(n for _, n in self.passes[n_passes:])
