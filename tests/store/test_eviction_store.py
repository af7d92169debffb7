"""Eviction against Neo4j: evicted objects read back through ``MapStore.load_objects`` give the map a mapper
holding everything makes, committed frame by frame (the worker's order)."""

from __future__ import annotations

import numpy as np
import pytest

from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig
from service.mapping.eviction import StoreLoader
from service.mapping.mapper import Mapper
from service.records import MapSpec, MapState, ObjectState
from service.store import codec, rows
from service.store.writer import MapStore
from tests.mapping.test_eviction import _tour

pytestmark = pytest.mark.neo4j


@pytest.mark.parametrize("cache_mib", [0.0, 0.05])
def test_a_tour_mapped_with_eviction_through_the_store_is_the_in_memory_map(
    store: MapStore, spec: MapSpec, cache_mib: float
) -> None:
    """Every read-back from the store, and with a cache of evicted objects too small for them all."""
    graphs = _tour(5, 50, spec.dense_dim, spec.semantic_dim)
    plain = Mapper(spec)
    loader = StoreLoader(store, spec.map_id)
    cfg = MappingConfig(eviction=EvictionConfig(after_frames=3, cache_mib=cache_mib))
    evicting = Mapper(spec, cfg, loader=loader)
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


def _as_first_layout(store: MapStore, map_id: str, states: list[ObjectState]) -> None:
    """Rewrite the map's alive nodes as schema 3's first layout wrote them: no ``state``, ``dense`` bytes."""
    rows_ = [{"id": o.id, "dense": codec.f32_to_bytes(o.dense)} for o in states]
    with store._driver.session(database=store.database) as s:
        s.run(
            "UNWIND $rows AS r MATCH (o:Object {id: r.id}) SET o.dense = r.dense REMOVE o.state", rows=rows_
        ).consume()
        left = s.run(
            "MATCH (o:Object {map_id: $m}) WHERE o.retired_frame IS NULL AND o.state IS NOT NULL "
            "RETURN count(o) AS n",
            m=map_id,
        ).single()
    assert left is not None and left["n"] == 0


def test_nodes_written_before_the_packed_state_load_the_same(store: MapStore, spec: MapSpec) -> None:
    """Nodes of the first schema-3 layout (vectors as lists of floats, ``dense`` bytes, no ``state``) read back as
    the packed ones do through every read of the working state, and the next commit rewrites them packed."""
    graphs = _tour(3, 13, spec.dense_dim, spec.semantic_dim)
    m = Mapper(spec)
    for g in graphs[:-1]:
        store.commit_frame(spec.map_id, m.integrate(g))
    state = m.state()
    ids = [o.id for o in state.objects]
    packed = store.load_objects(spec.map_id, ids)
    assert len(packed[0]) == len(ids) > 5 and packed[1]
    _as_first_layout(store, spec.map_id, list(state.objects))
    legacy = store.load_objects(spec.map_id, ids)
    assert [o.id for o in legacy[0]] == ids and legacy[1] == packed[1]
    for a, b in zip(legacy[0], packed[0], strict=True):
        assert rows.state_bytes(a) == rows.state_bytes(b) and np.array_equal(a.voxels, b.voxels)
    assert state_diffs(store.load_state(spec.map_id), state) == []
    recent, idle, _, _ = store.load_recent_state(spec.map_id, 0)
    assert idle == () and state_diffs(recent, state) == []
    d = m.integrate(graphs[-1])
    store.commit_frame(spec.map_id, d)
    written = [o.id for o in d.objects if o.retired_frame is None]
    with store._driver.session(database=store.database) as s:
        r = s.run(
            "MATCH (o:Object) WHERE o.id IN $ids RETURN count(o.state) AS packed, count(o.dense) AS dense",
            ids=written,
        ).single()
    assert written and r is not None and (r["packed"], r["dense"]) == (len(written), 0)
    assert state_diffs(store.load_state(spec.map_id), m.state()) == []
