"""Eviction against Neo4j: evicted objects read back through ``MapStore.load_objects`` give the map a mapper
holding everything makes, committed frame by frame (the worker's order)."""

from __future__ import annotations

import pytest

from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig
from service.mapping.eviction import StoreLoader
from service.mapping.mapper import Mapper
from service.records import MapSpec
from service.store.writer import MapStore
from tests.mapping.test_eviction import _tour

pytestmark = pytest.mark.neo4j


def test_a_tour_mapped_with_eviction_through_the_store_is_the_in_memory_map(
    store: MapStore, spec: MapSpec
) -> None:
    graphs = _tour(5, 50, spec.dense_dim, spec.semantic_dim)
    plain = Mapper(spec)
    loader = StoreLoader(store, spec.map_id)
    evicting = Mapper(spec, MappingConfig(eviction=EvictionConfig(after_frames=3)), loader=loader)
    merges = 0
    for g in graphs:
        want, got = plain.integrate(g), evicting.integrate(g)
        assert delta_diffs(got, want) == [], f"frame {g.frame_idx}"
        store.commit_frame(spec.map_id, got)
        merges += len(got.merges)
    ev = evicting.eviction
    assert ev is not None and ev.read_back > 20 and loader.reads > 5 and merges > 0
    assert evicting.n_in_memory < evicting.n_objects == plain.n_objects
    assert state_diffs(store.load_state(spec.map_id), plain.state()) == []
    assert state_diffs(evicting.state(), plain.state()) == []


def test_load_objects_leaves_out_retired_and_unknown_objects(store: MapStore, spec: MapSpec) -> None:
    graphs = _tour(3, 12, spec.dense_dim, spec.semantic_dim)
    m = Mapper(spec)
    retired: list[str] = []
    for g in graphs:
        d = m.integrate(g)
        store.commit_frame(spec.map_id, d)
        retired += [o.id for o in d.objects if o.retired_frame is not None]
    state = m.state()
    alive = [o.id for o in state.objects]
    assert retired
    objs, preds = store.load_objects(spec.map_id, [*alive[:3], retired[0], f"{spec.map_id}:O99999"])
    assert [o.id for o in objs] == alive[:3]
    assert (
        state_diffs(
            state.__class__(spec, state.last_frame, tuple(objs), tuple(preds), state.next_object_seq),
            state.__class__(
                spec,
                state.last_frame,
                state.objects[:3],
                tuple(p for p in state.predicates if p.subject in alive[:3] or p.object in alive[:3]),
                state.next_object_seq,
            ),
        )
        == []
    )
    assert store.load_objects(spec.map_id, []) == ([], [])
