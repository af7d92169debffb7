"""A pruned object in the store (``PruneConfig``): retired in its frame's commit with its reason and its live
predicates; the map as of an earlier frame still shows it, with the predicate live then."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import InvalidInput
from service.mapping import synthetic as syn
from service.mapping.config import MappingConfig, PruneConfig
from service.mapping.mapper import Mapper
from service.store.models import ObjectQuery, Observation

TABLE = ([0.0, 0.0, 0.0], [1.0, 0.6, 0.4])
CUP = ([0.4, 0.2, 0.4], [0.6, 0.4, 0.6])  # 64 cells on the table, seen in frame 0 only


@pytest.mark.neo4j
def test_a_pruned_object_is_retired_with_its_reason_and_the_past_still_shows_it(store, reader, spec) -> None:
    mid = spec.map_id
    m = Mapper(spec, MappingConfig(prune=PruneConfig(enabled=True, min_observations=2, grace_frames=2)))

    def seg(box, seed: int, k: int):
        dense = syn.jitter(syn.unit(spec.dense_dim, seed), 0.02, 10 * seed + k)
        return syn.box_segment(box[0], box[1], dense, syn.unit(spec.semantic_dim, seed), spec.voxel_size)

    frames = [[seg(TABLE, 1, 0), seg(CUP, 2, 0)], [seg(TABLE, 1, 1)], [seg(TABLE, 1, 2)], [seg(TABLE, 1, 3)]]
    deltas = [m.integrate(syn.local_graph(k, segs)) for k, segs in enumerate(frames)]
    table, cup = f"{mid}:O0", f"{mid}:O1"
    on = (cup, "STANDING_ON", table)
    assert on in {(p.subject, p.predicate, p.object) for p in deltas[0].predicates}
    assert deltas[2].predicates_removed == (on,)
    for d in deltas:
        assert store.commit_frame(mid, d).applied

    # Now: the cup is retired (pruned, in frame 2), its predicate with it; nothing else changed.
    assert [o.id for o in reader.objects(mid, ObjectQuery(limit=100))] == [table]
    listed = {o.id: o for o in reader.objects(mid, ObjectQuery(include_retired=True, limit=100))}
    assert (listed[cup].retired_frame, listed[cup].retired_reason) == (2, "pruned")
    assert (listed[table].retired_frame, listed[table].retired_reason) == (None, None)
    detail = reader.object_detail(cup)
    assert (detail.retired_frame, detail.retired_reason, detail.merged_into) == (2, "pruned", None)
    assert [(r["predicate"], r["other"], r["retired_frame"]) for r in detail.relations] == [
        ("STANDING_ON", table, 2)
    ]
    ln = reader.lineage(cup)
    assert (ln.retired_frame, ln.retired_reason, ln.merged_into) == (2, "pruned", None)
    assert ln.observations == (Observation(0, f"{mid}:F0:S1", cup),)
    assert store.load_state(mid).objects[0].id == table and len(store.load_state(mid).objects) == 1
    assert store.load_state(mid).predicates == ()

    # As of frames 0 and 1 the cup is there, standing on the table; as of frame 2 it is gone.
    for n in (0, 1):
        snaps = {s.id: s for s in reader.objects_as_of(mid, n)}
        assert sorted(snaps) == [table, cup]
        np.testing.assert_array_equal(snaps[cup].voxels, np.unique(deltas[0].segments[1].voxels, axis=0))
        past = reader.export(mid, as_of=n)
        assert {(p.subject, p.predicate, p.object) for p in past.predicates} == {on}
    assert [s.id for s in reader.objects_as_of(mid, 2)] == [table]
    assert reader.export(mid, as_of=2).predicates == ()
    assert reader.frame_changes(mid, 2).predicates_retired == (on,)


@pytest.mark.neo4j
def test_a_reason_on_an_alive_object_or_outside_the_closed_set_is_refused(store, spec) -> None:
    from dataclasses import replace

    m = Mapper(spec)
    d = m.integrate(
        syn.local_graph(
            0,
            [
                syn.box_segment(
                    *TABLE, syn.unit(spec.dense_dim, 1), syn.unit(spec.semantic_dim, 1), spec.voxel_size
                )
            ],
        )
    )
    alive = replace(d, objects=(replace(d.objects[0], retired_reason="pruned"),))
    with pytest.raises(InvalidInput, match="retired_reason 'pruned'"):
        store.commit_frame(spec.map_id, alive)
    odd = replace(d, objects=(replace(d.objects[0], retired_frame=0, retired_reason="lost"),))
    with pytest.raises(InvalidInput, match="expected one of"):
        store.commit_frame(spec.map_id, odd)
