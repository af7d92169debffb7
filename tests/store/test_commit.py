"""commit_frame against the real Neo4j: atomicity, idempotency, ordering, fencing, validation, vector index."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

import cypher
from service.bench.synthetic_map import SyntheticMap
from service.errors import Conflict, InvalidInput, NotFound
from service.records import MapSpec, Predicate


def _gen(spec: MapSpec, **kw: int) -> SyntheticMap:
    args = {"segments_per_frame": 6, "new_per_frame": 3, "voxels_per_object": 50, "predicates_per_frame": 2}
    args.update(kw)
    return SyntheticMap(spec, seed=7, **args)


def _count(driver, map_id: str, frame_idx: int) -> dict[str, int]:
    with driver.session() as s:
        rec = s.run(
            "RETURN COUNT { MATCH (f:Frame {map_id: $m, idx: $i}) } AS frames, "
            "COUNT { MATCH (s:Segment {map_id: $m, frame_idx: $i}) } AS segments, "
            "COUNT { MATCH (o:Object {map_id: $m}) } AS objects, "
            "COUNT { MATCH (:Object {map_id: $m})-[r]->() } AS rels",
            m=map_id,
            i=frame_idx,
        ).single()
    return dict(rec)


@pytest.mark.parametrize("failing_step", ["segments", "relations"])
def test_injected_failure_leaves_no_trace_and_retry_applies(
    store, spec, driver, fingerprint, failing_step
) -> None:
    gen = _gen(spec)
    store.commit_frame(spec.map_id, gen.next_delta())
    before_state = store.load_state(spec.map_id)
    before = fingerprint(spec.map_id)
    delta = gen.next_delta()
    assert delta.created and delta.predicates

    def boom(step: str) -> None:
        if step == failing_step:
            raise RuntimeError(f"injected after the {step} write")

    store._fault_hook = boom
    try:
        with pytest.raises(RuntimeError, match="injected"):
            store.commit_frame(spec.map_id, delta)
    finally:
        store._fault_hook = None
    assert fingerprint(spec.map_id) == before
    assert _count(driver, spec.map_id, 1)["frames"] == 0
    assert _count(driver, spec.map_id, 1)["segments"] == 0
    after_state = store.load_state(spec.map_id)
    assert after_state.last_frame == 0
    assert after_state.next_object_seq == before_state.next_object_seq
    assert [o.id for o in after_state.objects] == [o.id for o in before_state.objects]
    # The same delta commits cleanly afterwards.
    assert store.commit_frame(spec.map_id, delta).applied
    assert _count(driver, spec.map_id, 1)["segments"] == len(delta.segments)
    assert store.last_frame(spec.map_id) == 1


def test_commit_twice_changes_nothing(store, spec, fingerprint) -> None:
    gen = _gen(spec)
    d0, d1 = gen.next_delta(), gen.next_delta(merge=True)
    assert store.commit_frame(spec.map_id, d0).applied
    r1 = store.commit_frame(spec.map_id, d1)
    assert (r1.frame_idx, r1.applied) == (1, True)
    graph = fingerprint(spec.map_id)
    again = store.commit_frame(spec.map_id, d1)
    assert (again.frame_idx, again.applied) == (1, False)
    assert store.commit_frame(spec.map_id, d0).applied is False  # an earlier frame re-sent: still a no-op
    assert fingerprint(spec.map_id) == graph
    n_nodes = sum(1 for row in graph if row[0] == "node")
    n_rels = sum(1 for row in graph if row[0] == "rel")
    # map + 2 frames + segments + objects + one version per object state written; FIRST_FRAME, NEXT,
    # OBSERVED_IN + ASSIGNED_TO per segment, merges, predicates
    n_segments = len(d0.segments) + len(d1.segments)
    n_versions = len(d0.objects) + len(d1.objects)
    assert n_nodes == 1 + 2 + n_segments + gen.next_seq + n_versions
    assert n_rels == 2 + 2 * n_segments + len(d1.merges) + len(d0.predicates) + len(d1.predicates)


def test_commit_reports_where_its_time_went(store, spec) -> None:
    import time

    d0 = _gen(spec).next_delta()
    t = time.perf_counter()
    result = store.commit_frame(spec.map_id, d0)
    wall_ms = (time.perf_counter() - t) * 1e3
    names = [k for k, _ in result.timings_ms]
    assert names == ["plan", "statements", "commit"]
    parts = dict(result.timings_ms)
    assert all(v >= 0.0 for v in parts.values())
    assert parts["statements"] > 0.0  # three statements ran against the server
    assert sum(parts.values()) <= wall_ms + 1e-6


def test_different_delta_for_committed_frame_is_a_conflict(store, spec) -> None:
    gen = _gen(spec)
    d0 = gen.next_delta()
    store.commit_frame(spec.map_id, d0)
    changed = replace(d0, predicates=(*d0.predicates[:-1], replace(d0.predicates[-1], score=0.1)))
    with pytest.raises(Conflict, match="frame 0 is already committed with different content"):
        store.commit_frame(spec.map_id, changed)


def test_out_of_order_frame_is_refused_and_strides_are_allowed(store, spec, driver) -> None:
    gen = _gen(spec, stride=5)
    d0, d5, d10 = gen.next_delta(), gen.next_delta(), gen.next_delta()
    store.commit_frame(spec.map_id, d0)
    store.commit_frame(spec.map_id, d10)
    with pytest.raises(Conflict, match="frame out of order: last committed is 10"):
        store.commit_frame(spec.map_id, d5)
    assert store.last_frame(spec.map_id) == 10
    with driver.session() as s:
        chain = s.run(
            "MATCH (m:Map {id: $m})-[:FIRST_FRAME]->(f:Frame) MATCH p = (f)-[:NEXT*0..]->(g:Frame) "
            "RETURN [x IN nodes(p) | x.idx] AS idx ORDER BY length(p) DESC LIMIT 1",
            m=spec.map_id,
        ).single()["idx"]
    assert chain == [0, 10]


def test_next_object_seq_follows_created_ids(store, spec) -> None:
    gen = _gen(spec)
    store.commit_frame(spec.map_id, gen.next_delta())
    store.commit_frame(spec.map_id, gen.next_delta())
    assert store.load_state(spec.map_id).next_object_seq == gen.next_seq == 6


def test_unknown_predicate_type_is_invalid_input_and_writes_nothing(store, spec, fingerprint) -> None:
    gen = _gen(spec)
    d0 = gen.next_delta()
    before = fingerprint(spec.map_id)
    bad = replace(d0, predicates=(Predicate(d0.created[0], "EATS", d0.created[1], 0.9),))
    with pytest.raises(InvalidInput, match="'EATS' is not one of STANDING_ON"):
        store.commit_frame(spec.map_id, bad)
    assert fingerprint(spec.map_id) == before


def test_segment_of_unknown_object_is_invalid_and_rolled_back(store, spec, fingerprint) -> None:
    gen = _gen(spec)
    d0 = gen.next_delta()
    ghost = f"{spec.map_id}:O999"
    bad = replace(d0, segments=(*d0.segments[:-1], replace(d0.segments[-1], object_id=ghost)))
    before = fingerprint(spec.map_id)
    with pytest.raises(InvalidInput, match="O999"):
        store.commit_frame(spec.map_id, bad)
    assert fingerprint(spec.map_id) == before


def test_wrong_dimension_and_foreign_ids_are_invalid(store, spec) -> None:
    gen = _gen(spec)
    d0 = gen.next_delta()
    o = d0.objects[0]
    with pytest.raises(InvalidInput, match="expects 16"):
        store.commit_frame(
            spec.map_id, replace(d0, objects=(replace(o, dense=np.zeros(8, np.float32)), *d0.objects[1:]))
        )
    with pytest.raises(InvalidInput, match="is not of the form"):
        store.commit_frame(spec.map_id, replace(d0, objects=(replace(o, id="other:O0"), *d0.objects[1:])))


def test_commit_to_unknown_map_is_not_found(store, map_id) -> None:
    spec = MapSpec(map_id=map_id, encoder="e", semantic_dim=384, dense_dim=16, voxel_size=0.05)
    with pytest.raises(NotFound, match=map_id):
        store.commit_frame(map_id, _gen(spec).next_delta())


def test_new_objects_are_queued_for_the_vector_index_and_found_once_indexed(store, spec, driver) -> None:
    gen = _gen(spec)
    d0 = gen.next_delta()
    result = store.commit_frame(spec.map_id, d0)
    assert result.embeddings_queued == len(d0.created)
    target = next(o for o in d0.objects if o.id == d0.created[1])
    query = (
        "CALL db.index.vector.queryNodes('object_embedding', 20, $v) YIELD node, score "
        "WHERE node.map_id = $m RETURN node.id AS id, score"
    )
    v = [float(x) for x in target.semantic]
    with driver.session() as s:
        assert s.run(query, v=v, m=spec.map_id).data() == []  # the commit wrote no index entry
        queued = s.run("MATCH (o:IndexPending {map_id: $m}) RETURN o.id AS id", m=spec.map_id).value()
    assert sorted(queued) == sorted(d0.created)
    assert store.index_embeddings(spec.map_id) == len(d0.created)
    assert store.index_embeddings(spec.map_id) == 0
    with driver.session() as s:
        rows = s.run(query, v=v, m=spec.map_id).data()
        assert s.run("MATCH (o:IndexPending {map_id: $m}) RETURN count(o)", m=spec.map_id).single()[0] == 0
    assert rows and rows[0]["id"] == target.id
    # The index scores on its scalar-quantized copy (quantization is on), so an exact match scores ~1, not 1.
    assert rows[0]["score"] == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(InvalidInput, match="limit must be a positive integer"):
        store.index_embeddings(spec.map_id, 0)


def test_map_spec_conflicts_name_the_difference(store, spec) -> None:
    assert store.ensure_map(spec) == spec
    assert store.get_map(spec.map_id) == spec
    with pytest.raises(Conflict, match=r"voxel_size stored 0\.05, given 0\.1"):
        store.ensure_map(replace(spec, voxel_size=0.1))
    with pytest.raises(Conflict, match="encoder stored 'conse-minilm', given 'clip'"):
        store.ensure_map(replace(spec, encoder="clip"))
    with pytest.raises(NotFound):
        store.get_map(spec.map_id + "-nope")


def test_list_maps_counts_alive_objects(store, spec, reader) -> None:
    gen = _gen(spec)
    store.commit_frame(spec.map_id, gen.next_delta())
    store.commit_frame(spec.map_id, gen.next_delta(merge=True))
    row = next(m for m in reader.list_maps() if m.map_id == spec.map_id)
    assert (row.encoder, row.last_frame, row.n_objects) == ("conse-minilm", 1, gen.next_seq - 1)


def test_store_rejects_a_map_of_another_embedding_dimension(store, map_id) -> None:
    with pytest.raises(Conflict, match="vector index has dimension 384"):
        store.ensure_map(
            MapSpec(map_id=map_id, encoder="clip", semantic_dim=512, dense_dim=16, voxel_size=0.05)
        )


@pytest.mark.parametrize("name", ["store/commit_begin", "store/commit_layers", "store/commit_relations"])
def test_commit_statements_take_one_map_parameter(name) -> None:
    # The plan cache keys plans by the parameters' types ([] and a list of maps, null and a string differ), so
    # with separate parameters a real map's frames compiled a new plan whenever their mix changed; a map
    # parameter's entries are not part of the key.
    assert set(re.findall(r"\$(\w+)", cypher.load(name))) == {"commit"}


def test_warm_up_writes_nothing_and_commits_follow(store, spec, fingerprint) -> None:
    gen = _gen(spec)
    store.commit_frame(spec.map_id, gen.next_delta())
    before = fingerprint(spec.map_id)
    store.warm_up(spec.map_id)
    assert fingerprint(spec.map_id) == before
    assert store.commit_frame(spec.map_id, gen.next_delta(merge=True)).applied
    assert store.last_frame(spec.map_id) == 1


def test_warm_up_of_unknown_map_is_not_found(store, map_id) -> None:
    with pytest.raises(NotFound):
        store.warm_up(map_id)


def test_load_state_returns_voxels_of_both_delta_widths_bit_exactly(store, spec, driver) -> None:
    d0 = _gen(spec, voxels_per_object=300).next_delta()
    far = d0.objects[0]
    cells = far.voxels.copy()
    cells[-1] = (2**31 - 1, -(2**31), 7)  # a row delta that does not fit in int16
    d0 = replace(d0, objects=(replace(far, voxels=cells), *d0.objects[1:]))
    store.commit_frame(spec.map_id, d0)
    with driver.session() as s:
        blobs = dict(
            s.run("MATCH (o:Object {map_id: $m}) RETURN o.id AS id, o.voxels AS v", m=spec.map_id).values()
        )
    assert blobs[far.id][:1] == b"\4" and {b[:1] for k, b in blobs.items() if k != far.id} == {b"\2"}
    state = store.load_state(spec.map_id)
    by_id = {o.id: o for o in state.objects}
    assert set(by_id) == {o.id for o in d0.objects}
    for o in d0.objects:
        got = by_id[o.id].voxels
        assert got.dtype == np.int32
        np.testing.assert_array_equal(got, o.voxels)
