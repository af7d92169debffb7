"""Process settings of a long-running, latency-bound worker.

Python's cyclic garbage collector runs its young generation every 700 net allocations by default. The mapper
allocates many small arrays and records per frame (none in reference cycles that refcounting would miss), so
the collector ran several times a frame, and each older-generation pass walked the whole map's state: the
mapping p95 at 1,000 objects fell from 30.0 to 19.7 ms with the thresholds below (`ssg bench mapping
--no-commit`, measured on 2 cores). Cycles are still collected, only less often.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

GC_THRESHOLDS: tuple[int, int, int] = (100_000, 50, 100)
"""Young-generation allocations between collections, and the two older generations' ratios."""


@contextmanager
def latency_gc() -> Iterator[None]:
    """Collect garbage at ``GC_THRESHOLDS`` inside the block; the previous thresholds come back after it."""
    before = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLDS)
    try:
        yield
    finally:
        gc.set_threshold(*before)
