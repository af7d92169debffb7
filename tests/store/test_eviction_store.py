"""Eviction against Neo4j: evicted objects read back through ``MapStore.load_objects`` give the map a mapper
holding everything makes, committed frame by frame (the worker's order)."""

from __future__ import annotations

import numpy as np
import pytest

from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig
from service.mapping.eviction import StoreLoader
from service.mapping.mapper import Mapper
from service.records import MapSpec, MapState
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


def test_load_recent_state_splits_the_stored_state_at_a_frame(store: MapStore, spec: MapSpec) -> None:
    m = Mapper(spec)
    for g in _tour(9, 16, spec.dense_dim, spec.semantic_dim):
        store.commit_frame(spec.map_id, m.integrate(g))
    full = store.load_state(spec.map_id)
    state, ids, lo, hi = store.load_recent_state(spec.map_id, 10)
    recent = {o.id for o in full.objects if o.last_frame >= 10}
    assert {o.id for o in state.objects} == recent and 0 < len(recent) < len(full.objects)
    assert (
        state_diffs(
            state,
            MapState(
                spec,
                full.last_frame,
                tuple(o for o in full.objects if o.id in recent),
                tuple(p for p in full.predicates if p.subject in recent or p.object in recent),
                full.next_object_seq,
                up=full.up,
            ),
        )
        == []
    )
    old = {o.id: o for o in full.objects if o.id not in recent}
    assert sorted(ids) == sorted(old) and lo.shape == hi.shape == (len(old), 3)
    for i, oid in enumerate(ids):
        assert np.array_equal(lo[i], old[oid].bbox_min) and np.array_equal(hi[i], old[oid].bbox_max)
