"""Stage 2's observation runs (``ObjectState.observed``, ``cannot_link``) through Neo4j: stored with the object, read
back bit-exact by ``load_state`` and the eviction's ``load_objects``; a map that keeps none stores none."""

from __future__ import annotations

import pytest

from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig, Stage2Config
from service.mapping.eviction import StoreLoader
from service.mapping.mapper import Mapper
from service.records import MapSpec
from service.store.writer import MapStore
from tests.mapping.test_eviction import _tour

pytestmark = pytest.mark.neo4j

KEPT = MappingConfig(stage2=Stage2Config(cannot_link=True, cannot_link_runs=4))


def _runs_property(store: MapStore, map_id: str) -> dict[str, list[int] | None]:
    with store._driver.session() as s:  # type: ignore[attr-defined]
        rows = s.run(
            "MATCH (o:Object {map_id: $m}) WHERE o.retired_frame IS NULL RETURN o.id AS id, o.observed_runs AS r",
            m=map_id,
        )
        return {r["id"]: r["r"] for r in rows}


def test_runs_are_stored_and_a_resumed_and_an_evicting_mapper_give_the_in_memory_map(
    store: MapStore, spec: MapSpec
) -> None:
    graphs = _tour(5, 30, spec.dense_dim, spec.semantic_dim)
    plain = Mapper(spec, KEPT)
    loader = StoreLoader(store, spec.map_id)
    evicting = Mapper(
        spec, KEPT.model_copy(update={"eviction": EvictionConfig(after_frames=3)}), loader=loader
    )
    for g in graphs[:20]:
        want, got = plain.integrate(g), evicting.integrate(g)
        assert delta_diffs(got, want) == [], f"frame {g.frame_idx}"
        store.commit_frame(spec.map_id, got)
    assert evicting.eviction is not None and evicting.eviction.read_back > 0
    stored = store.load_state(spec.map_id)
    assert state_diffs(stored, plain.state()) == []
    runs = {o.id: o.observed for o in plain.state().objects}
    assert all(runs.values()) and max(len(r or ()) for r in runs.values()) > 1
    assert _runs_property(store, spec.map_id) == {
        k: [v for r in rs or () for v in r] for k, rs in runs.items()
    }
    # What a worker with eviction resumes from: the recent objects, with their runs.
    recent, ids, _, _ = store.load_recent_state(spec.map_id, 15)
    want = {o.id: o.observed for o in stored.objects if o.last_frame >= 15}
    assert ids and {o.id: o.observed for o in recent.objects} == want
    resumed = Mapper(spec, KEPT, stored)
    for g in graphs[20:]:
        want, got = plain.integrate(g), resumed.integrate(g)
        assert delta_diffs(got, want) == [], f"frame {g.frame_idx}"
        store.commit_frame(spec.map_id, got)
    assert state_diffs(store.load_state(spec.map_id), plain.state()) == []


def test_a_map_that_keeps_no_runs_stores_none_and_loads_without_them(store: MapStore, spec: MapSpec) -> None:
    m = Mapper(spec, MappingConfig(stage2=Stage2Config(cannot_link=False)))
    for g in _tour(5, 6, spec.dense_dim, spec.semantic_dim):
        store.commit_frame(spec.map_id, m.integrate(g))
    props = _runs_property(store, spec.map_id)
    assert props and set(props.values()) == {None}
    state = store.load_state(spec.map_id)
    assert {o.observed for o in state.objects} == {None}
    objs, _ = store.load_objects(spec.map_id, [o.id for o in state.objects])
    assert {o.observed for o in objs} == {None}
    # Switched on for a stored map: its objects start their runs when they are next observed.
    resumed = Mapper(spec, KEPT, state)
    d = resumed.integrate(_tour(5, 7, spec.dense_dim, spec.semantic_dim)[6])
    seen = {s.object_id for s in d.segments}
    assert {o.id: o.observed for o in d.objects if o.id in seen and o.retired_frame is None} == {
        oid: ((6, 6),) for oid in seen if oid in {o.id for o in resumed.state().objects}
    }
