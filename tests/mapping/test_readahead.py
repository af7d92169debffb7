"""Reading ahead (``service.mapping.readahead``): a frame's start done on a thread beside the commit of the frame
before gives the map a mapper holding everything makes, whether the read lands before or after that commit."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pytest

from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig
from service.mapping.eviction import MemoryLoader
from service.mapping.mapper import Mapper
from service.records import LocalGraph, ObjectState, Predicate
from tests.mapping.test_eviction import _Recording, _spec, _tour


def _evicting(after: int, cache_mib: float = 0.0) -> MappingConfig:
    return MappingConfig(eviction=EvictionConfig(after_frames=after, cache_mib=cache_mib))


def _run_ahead(
    graphs: list[LocalGraph], after: int, *, read_first: bool, cache_mib: float = 0.0
) -> tuple[Mapper, Mapper]:
    """A plain mapper, and one with eviction that starts each frame while the one before is committed: its read
    finishes before that commit (``read_first``: it sees the store without the frame before) or runs beside it."""
    plain_model, ev_model = _Recording(), _Recording()
    plain = Mapper(_spec(), predicate_model=plain_model)
    store = MemoryLoader()
    m = Mapper(_spec(), _evicting(after, cache_mib), predicate_model=ev_model, loader=store)
    for k, g in enumerate(graphs):
        want, got = plain.integrate(g), m.integrate(g)
        assert delta_diffs(got, want) == [], f"frame {g.frame_idx}"
        if k + 1 < len(graphs):
            m.prefetch(graphs[k + 1])
            if read_first:
                m.read_ahead.wait()
        store.apply(got)
    assert ev_model.contexts == plain_model.contexts
    assert state_diffs(m.state(), plain.state()) == []
    assert m.read_ahead.taken == len(graphs) - 1
    return plain, m


@pytest.mark.parametrize("read_first", [True, False])
@pytest.mark.parametrize(
    ("seed", "after", "cache_mib"), [(3, 2, 0.0), (11, 1, 0.0), (5, 4, 0.0), (3, 2, 0.05)]
)
def test_a_tour_read_ahead_gives_the_same_map(
    seed: int, after: int, cache_mib: float, read_first: bool
) -> None:
    """Also with a cache of evicted objects too small for them all (read ahead from both it and the loader)."""
    _, m = _run_ahead(_tour(seed, 60), after, read_first=read_first, cache_mib=cache_mib)
    ev = m.eviction
    assert ev is not None and ev.evictions > 20 and ev.read_back > 20
    if cache_mib:
        assert ev.cache is not None and ev.cache.hits > 10 and ev.cache.misses > 10


def test_a_predicate_the_frame_before_retires_is_not_read_back_ahead_of_its_commit() -> None:
    """A chair stands on a floor, then on a duplicate of that floor (another feature: a new object). The frame
    that sees the duplicate retires the chair's STANDING_ON the first floor (one support per subject), and the
    first floor, idle, leaves memory at the end of it. The next frame sees the duplicate again, which reads the
    first floor back ahead of that commit: the store still holds the old support, which must not come back."""
    vs = 0.05
    sem = syn.unit(16, 4)
    floor = syn.box_segment([0, 0, 0], [2.0, 2.0, 0.1], np.eye(32, dtype=np.float32)[0], sem, vs)
    again = syn.box_segment([0, 0, 0], [2.0, 2.0, 0.1], np.eye(32, dtype=np.float32)[1], sem, vs)
    chair = syn.box_segment([0.8, 0.8, 0.1], [1.2, 1.2, 0.6], syn.unit(32, 3), sem, vs)
    away = syn.box_segment([20, 0, 0], [20.3, 0.3, 0.3], syn.unit(32, 9), sem, vs)
    graphs = [syn.local_graph(k, [floor, chair]) for k in (0, 1)]
    graphs += [syn.local_graph(k, [away]) for k in range(2, 10)]
    graphs += [syn.local_graph(10, [again, chair]), syn.local_graph(11, [again])]
    # Eviction after 8 frames looks every 2: the first floor (last seen at 1) stays in memory, idle, until the
    # end of frame 10, where the chair's support moves.
    plain, m = _run_ahead(graphs, 8, read_first=True)
    supports = [(p.subject, p.predicate, p.object) for p in plain.state().predicates]
    assert supports == [("m:O1", "STANDING_ON", "m:O3")]
    ev = m.eviction
    assert ev is not None and ev.evictions >= 1 and ev.read_back >= 1


def test_a_read_ahead_for_another_graph_is_not_taken() -> None:
    graphs = _tour(3, 12)
    plain = Mapper(_spec())
    store = MemoryLoader()
    m = Mapper(_spec(), _evicting(2), loader=store)
    for k, g in enumerate(graphs):
        if k == 4:
            m.prefetch(graphs[5])  # not the next frame: dropped by frame 4's integration
        if k == 7:
            m.prefetch(_tour(3, 12)[7])  # equal to frame 7, but another graph
        got = m.integrate(g)
        assert delta_diffs(got, plain.integrate(g)) == []
        store.apply(got)
    assert m.read_ahead.taken == 0
    assert state_diffs(m.state(), plain.state()) == []


class _FailingOffThread(MemoryLoader):
    """A store that fails every read made off the main thread (a read ahead during an outage)."""

    def __init__(self) -> None:
        super().__init__()
        self.failed = 0

    def load_objects(self, ids: Sequence[str]) -> tuple[list[ObjectState], list[Predicate]]:
        if threading.current_thread() is not threading.main_thread():
            self.failed += 1
            raise ConnectionError("Neo4j away")
        return super().load_objects(ids)


def test_a_failed_read_ahead_is_redone_by_the_integration() -> None:
    graphs = _tour(5, 40)
    plain = Mapper(_spec())
    store = _FailingOffThread()
    m = Mapper(_spec(), _evicting(2), loader=store)
    for k, g in enumerate(graphs):
        got = m.integrate(g)
        assert delta_diffs(got, plain.integrate(g)) == []
        if k + 1 < len(graphs):
            m.prefetch(graphs[k + 1])
        store.apply(got)
    ev = m.eviction
    assert ev is not None and ev.read_back > 20 and store.failed > 0
    assert m.read_ahead.taken == len(graphs) - 1 - store.failed  # a frame whose read failed did it itself
    assert state_diffs(m.state(), plain.state()) == []


def test_without_eviction_the_segments_are_prepared_ahead() -> None:
    graphs = _tour(7, 10)
    plain, m = Mapper(_spec()), Mapper(_spec())
    for k, g in enumerate(graphs):
        assert delta_diffs(m.integrate(g), plain.integrate(g)) == []
        if k + 1 < len(graphs):
            m.prefetch(graphs[k + 1])
    assert m.read_ahead.taken == len(graphs) - 1
    bad = syn.local_graph(10, [syn.box_segment([0, 0, 0], [0.2, 0.2, 0.2], np.ones(5), np.ones(16), 0.05)])
    m.prefetch(bad)  # the read ahead fails; the integration raises the error itself
    with pytest.raises(Exception, match="dense feature has shape"):
        m.integrate(bad)
