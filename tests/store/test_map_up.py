"""The map's up axis on its :Map node: written in the transaction of the frame that sets or changes it, read back
by load_state, and continued by a mapper resumed from the store."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service.bench.synthetic_map import SyntheticMap
from service.errors import InvalidInput
from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs
from service.mapping.config import MappingConfig
from service.mapping.mapper import Mapper
from service.records import MapSpec, MapUp


def _props(driver, map_id: str) -> dict:
    with driver.session() as s:
        rec = s.run(
            "MATCH (m:Map {id: $m}) RETURN m.up AS up, m.up_source AS src, m.up_frame AS f", m=map_id
        ).single()
    return dict(rec)


def test_the_frame_that_sets_the_axis_stores_it_and_later_frames_keep_it(store, spec, driver) -> None:
    gen = SyntheticMap(spec, seed=3, segments_per_frame=3, new_per_frame=2, voxels_per_object=30)
    assert store.load_state(spec.map_id).up is None
    given = MapUp((0.0, -1.0, 0.0), "given", 0)
    store.commit_frame(spec.map_id, replace(gen.next_delta(), up=given))
    assert _props(driver, spec.map_id) == {"up": [0.0, -1.0, 0.0], "src": "given", "f": 0}
    store.commit_frame(spec.map_id, gen.next_delta())  # unchanged: nothing written
    assert store.load_state(spec.map_id).up == given
    est = MapUp((0.0, 0.6, 0.8), "estimated", 2)
    store.commit_frame(spec.map_id, replace(gen.next_delta(), up=est))
    assert store.load_state(spec.map_id).up == est
    for bad in (MapUp((0.0, 0.0, 2.0), "given", 3), MapUp((0.0, 0.0, 1.0), "guessed", 3)):
        with pytest.raises(InvalidInput, match="up"):
            store.commit_frame(spec.map_id, replace(gen.next_delta(), up=bad))


@pytest.mark.parametrize("k", [3, 11])
def test_a_mapper_resumed_from_the_store_continues_the_estimate(store, spec: MapSpec, k: int) -> None:
    scene = syn.SyntheticScene(
        dense_dim=spec.dense_dim, semantic_dim=spec.semantic_dim, voxel_size=spec.voxel_size, seed=4, row=6
    )
    scene.add_objects(16)
    graphs = [scene.observe(i, scene.neighbourhood(8), split_prob=0.2) for i in range(22)]
    cfg = MappingConfig(up="auto")
    straight = Mapper(spec, cfg)
    deltas = [straight.integrate(g) for g in graphs]
    assert sum(d.up is not None for d in deltas) >= 2  # estimated at frame 0, 10 and 20
    first = Mapper(spec, cfg)
    for g in graphs[: k + 1]:
        store.commit_frame(spec.map_id, first.integrate(g))
    state = store.load_state(spec.map_id)
    assert state.up == first.state().up and state.up is not None and state.up.source == "estimated"
    resumed = Mapper(spec, cfg, state)
    for g, d in zip(graphs[k + 1 :], deltas[k + 1 :], strict=True):
        assert delta_diffs(resumed.integrate(g), d) == []
    assert np.allclose(resumed.up, straight.up)


def test_get_map_shows_the_stored_axis_and_how_it_was_obtained(store, spec, driver) -> None:
    from service.api.views import map_public, maps_public
    from service.store.reader import MapReader

    gen = SyntheticMap(spec, seed=5, segments_per_frame=3, new_per_frame=2, voxels_per_object=30)
    store.commit_frame(spec.map_id, gen.next_delta())
    with driver.session() as session:
        before = map_public(MapReader(session).map_info(spec.map_id))
    assert (before.up, before.up_source, before.last_frame) == (None, None, 0)
    store.commit_frame(spec.map_id, replace(gen.next_delta(), up=MapUp((0.0, -1.0, 0.0), "estimated", 1)))
    with driver.session() as session:
        shown = map_public(MapReader(session).map_info(spec.map_id))
        listed = maps_public(MapReader(session).list_maps()).maps
    assert next(m for m in listed if m.map_id == spec.map_id) == shown
    assert (shown.up, shown.up_source, shown.last_frame) == ([0.0, -1.0, 0.0], "estimated", 1)
    assert shown.model_dump(mode="json")["up"] == [0.0, -1.0, 0.0]
