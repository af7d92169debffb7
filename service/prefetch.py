"""``Prefetch``: a function mapped over an iterable on its own thread, a bounded number of results ahead.

The worker perceives frame n+1 while frame n is associated and committed: perception (torch) and the commit
(the Bolt socket, Neo4j's CPU) both release the GIL for most of their time, so two threads overlap them.
Results come out in input order (one producer thread, one FIFO queue); at most ``depth`` finished results
wait, so a slow consumer stops the producer (backpressure) instead of letting results pile up in memory; an
exception of the producer (or of the iterable) is raised in the consumer at the item where it happened.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_POLL_S = 0.1
"""How often a blocked producer looks whether the consumer has gone."""


class _End:
    pass


class _Failed:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


class Prefetch(Generic[T, R]):
    """``fn`` over ``items`` on a thread of its own, at most ``depth`` results ahead of the consumer.

    Iterate it once (results in input order); ``close`` (or leaving a ``with`` block) stops the producer and
    waits for it, also when the consumer stops early.

    Args:
        items: the inputs, consumed on the producer thread only.
        fn: the work per item (runs on the producer thread).
        depth: finished results waiting at most (>= 1); the producer computes one more, then blocks.
        name: the thread's name.
    """

    def __init__(self, items: Iterable[T], fn: Callable[[T], R], *, depth: int, name: str = "prefetch"):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.depth = depth
        self._items, self._fn = items, fn
        self._queue: queue.Queue[R | _End | _Failed] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._produce, name=name, daemon=True)
        self._thread.start()

    def __iter__(self) -> Iterator[R]:
        while True:
            got = self._queue.get()
            if isinstance(got, _End):
                return
            if isinstance(got, _Failed):
                raise got.exc
            yield got

    def peek(self) -> R | None:
        """The next result if it is done already (it stays the next), else None; never waits. For the consumer
        to start work on the next item early (``Mapper.prefetch``)."""
        with self._queue.mutex:  # the queue's own lock: its deque is read, not changed
            got = self._queue.queue[0] if self._queue.queue else None
        return None if got is None or isinstance(got, _End | _Failed) else got

    def _produce(self) -> None:
        try:
            for item in self._items:
                if self._stop.is_set():
                    return
                if not self._put(self._fn(item)):
                    return
            self._put(_End())
        except BaseException as exc:  # handed to the consumer, which raises it
            self._put(_Failed(exc))

    def _put(self, value: R | _End | _Failed) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(value, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the producer after its current item and wait for it (``timeout_s`` at most)."""
        self._stop.set()
        self._thread.join(timeout=timeout_s)

    def __enter__(self) -> Prefetch[T, R]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
