"""The start of a frame's integration, done ahead on a thread while the caller commits the frame before.

What ``Mapper.integrate`` does first with a local graph depends only on the graph and on the mapper's state
after the frame before, never on that frame's commit: preparing the segments and, with eviction, reading back
from the store the evicted objects stages 1 and 2 may look at (``Eviction.for_frame``, ``Eviction.fetch``;
``service.mapping.eviction`` says why that read may run before the commit). ``Mapper.prefetch(local)``
starts it on a thread of its own (``Ahead``); with ``mapping.eviction.read_ahead`` the worker calls it once
frame n is associated, when perception has frame n+1 ready, so the read overlaps frame n's commit instead of
following it (on 2 cores shared with Neo4j the overlap slowed that commit more than it saved; README). ``ReadAhead.begin`` gives
the integration of that very graph the work done, or does it on the caller's thread when there is none (no
prefetch, another graph, another integration in between, or a failure: the work is then redone, and raises,
there). The results are the same either way.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from service.mapping.eviction import Eviction, ReadBack
from service.mapping.objects import Obj, Prepared
from service.records import LocalGraph

Work = Callable[[], tuple[list[Prepared], ReadBack | None]]


class Ahead:
    """``work`` on a thread of its own: a frame's prepared segments and, with eviction, its ``ReadBack``.

    Args:
        local: the frame's local graph; only its own integration takes the result.
        epoch: the mapper's count of integrations begun when the work started; the result is stale after another.
        work: reads the mapper's state only (the mapper does not integrate until the result is taken).
    """

    def __init__(self, local: LocalGraph, epoch: int, work: Work) -> None:
        self.local, self.epoch = local, epoch
        self._work = work
        self._out: tuple[list[Prepared], ReadBack | None] | None = None
        self.error: BaseException | None = None
        """What the work raised (then ``take`` gives nothing and the integration does the work itself)."""
        self._thread = threading.Thread(target=self._run, name="ssg-read-ahead", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self._out = self._work()
        except BaseException as exc:  # redone by the integration on its own thread, which raises it there
            self.error = exc

    def wait(self) -> None:
        """Until the work is done."""
        self._thread.join()

    def take(self, local: LocalGraph, epoch: int) -> tuple[list[Prepared], ReadBack | None] | None:
        """The result for the integration of ``local`` at ``epoch``, once done; None when the work was for
        another graph, is stale or failed."""
        self.wait()
        if local is not self.local or epoch != self.epoch:
            return None
        return self._out


class ReadAhead:
    """A mapper's read ahead: at most one ``Ahead``, and the count of integrations that makes one stale.

    Args:
        eviction: the mapper's eviction (None: only the segments are prepared ahead).
        prepare: a local graph's prepared segments (``Mapper._prepare``).
        map_id: the map's id (the evicted objects' ids are formed from it).
        cap: ``MappingConfig.max_voxels``.
    """

    def __init__(
        self,
        eviction: Eviction | None,
        prepare: Callable[[LocalGraph], list[Prepared]],
        map_id: str,
        cap: int,
    ) -> None:
        self._ev, self._prepare, self._map_id, self._cap = eviction, prepare, map_id, cap
        self._ahead: Ahead | None = None
        self.epoch = 0
        self.taken = 0
        """Integrations that took work done ahead."""
        self.last_wait_ms = 0.0
        """How long the last integration waited for its work ahead to finish (0 without one)."""

    def _read(self, prepared: list[Prepared], grid: Any, objs: dict[int, Obj]) -> ReadBack | None:
        """The read-back of the evicted objects stages 1 and 2 may look at (None without eviction)."""
        ev = self._ev
        if ev is None:
            return None
        seqs = ev.for_frame(prepared, grid, objs)
        return ev.fetch(seqs, self._map_id, self._cap)

    def read(self, seqs: Iterable[int]) -> ReadBack | None:
        """Those of these objects that are evicted, read back now (the predicate stage's ends of live
        predicates; None without eviction)."""
        ev = self._ev
        return None if ev is None else ev.fetch(ev.among(seqs), self._map_id, self._cap)

    def start(self, local: LocalGraph, grid: Any, objs: dict[int, Obj]) -> None:
        """Start the work of ``local``'s integration against the mapper's current state (its box grid and
        objects, which nothing may change until ``begin``)."""
        self.drop()

        def work() -> tuple[list[Prepared], ReadBack | None]:
            prepared = self._prepare(local)
            return prepared, self._read(prepared, grid, objs)

        self._ahead = Ahead(local, self.epoch, work)

    def wait(self) -> None:
        """Until the work ahead, if any, is done."""
        if self._ahead is not None:
            self._ahead.wait()

    def drop(self) -> None:
        """Forget the work ahead, once it is done (it reads the mapper's state: never beside a change)."""
        if self._ahead is not None:
            self._ahead.wait()
            self._ahead = None

    def begin(
        self, local: LocalGraph, grid: Any, objs: dict[int, Obj]
    ) -> tuple[list[Prepared], ReadBack | None]:
        """An integration of ``local`` begins: its prepared segments and read-back, done ahead if they were."""
        ahead, self._ahead = self._ahead, None
        t = time.perf_counter()
        done = ahead.take(local, self.epoch) if ahead is not None else None
        self.last_wait_ms = (time.perf_counter() - t) * 1e3
        self.epoch += 1
        if done is not None:
            self.taken += 1
            return done
        prepared = self._prepare(local)
        return prepared, self._read(prepared, grid, objs)
