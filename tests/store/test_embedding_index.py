"""The vector index holds a copy of each object's embedding that is refreshed only when it has drifted.

``Object.embedding`` is the exact running mean (what ``load_state`` returns, bit-exact). A commit queues an
object (``:IndexPending``) when it is new or the cosine of its exact embedding to ``embedding_indexed`` would
fall below ``EMBEDDING_REFRESH_COSINE``; ``index_embeddings`` then writes the copies. Text queries re-score the
index's candidates, and score every queued object, with the exact embedding.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import numpy as np
import pytest

import cypher
from service.bench.synthetic_map import SyntheticMap
from service.errors import Conflict
from service.records import FrameDelta
from service.store.schema import EMBEDDING_REFRESH_COSINE, VECTOR_INDEX, VECTOR_PROPERTY


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v)).astype(np.float32)


def _towards(a: np.ndarray, b: np.ndarray, cos: float) -> np.ndarray:
    """A unit vector in the plane of unit vectors a and b (b not parallel to a) at cosine ``cos`` from a."""
    ortho = _unit(b - float(a @ b) * a)
    return _unit(cos * a + np.sqrt(1.0 - cos * cos) * ortho)


def _update(delta: FrameDelta, frame: int, **semantics: np.ndarray) -> FrameDelta:
    """A frame that rewrites only the given objects' state, with new exact embeddings."""
    objs = {o.id: o for o in delta.objects}
    return FrameDelta(
        frame=replace(delta.frame, frame_idx=frame),
        segments=(),
        created=(),
        objects=tuple(replace(objs[oid], semantic=v, last_frame=frame) for oid, v in semantics.items()),
    )


def _stored(driver, oid: str) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """The exact embedding, the indexed copy (None: not written) and whether the object is queued."""
    with driver.session() as s:
        r = s.run(
            "MATCH (o:Object {id: $id}) RETURN o.embedding AS e, o.embedding_indexed AS i, o:IndexPending AS q",
            id=oid,
        ).single()
    indexed = None if r["i"] is None else np.asarray(r["i"], np.float32)
    return np.asarray(r["e"], np.float32), indexed, bool(r["q"])


def _first_frame(spec) -> FrameDelta:
    # Seeded by the map id: the shared test database holds many maps, and equal vectors in other maps
    # would crowd this map's objects out of the index's top k.
    seed = zlib.crc32(spec.map_id.encode())
    gen = SyntheticMap(spec, seed=seed, segments_per_frame=3, new_per_frame=3, voxels_per_object=20)
    return gen.next_delta()


def test_small_drift_keeps_the_indexed_copy_and_a_large_one_rewrites_it(store, spec, driver) -> None:
    d0 = _first_frame(spec)
    store.commit_frame(spec.map_id, d0)
    o = d0.objects[0]
    exact, indexed, queued = _stored(driver, o.id)
    assert np.array_equal(exact, o.semantic) and indexed is None and queued
    assert store.index_embeddings(spec.map_id) == len(d0.objects)
    exact, indexed, queued = _stored(driver, o.id)
    assert np.array_equal(indexed, o.semantic) and not queued

    other = d0.objects[1].semantic
    small = _towards(o.semantic, other, 0.995)  # within the refresh cosine of the indexed copy
    assert store.commit_frame(spec.map_id, _update(d0, 1, **{o.id: small})).embeddings_queued == 0
    exact, indexed, queued = _stored(driver, o.id)
    assert np.array_equal(exact, small)
    assert np.array_equal(indexed, o.semantic) and not queued

    # Drifts add up against the indexed copy, not against the previous exact embedding.
    further = _towards(o.semantic, other, EMBEDDING_REFRESH_COSINE - 0.005)
    assert float(further @ small) > EMBEDDING_REFRESH_COSINE
    assert store.commit_frame(spec.map_id, _update(d0, 2, **{o.id: further})).embeddings_queued == 1
    exact, indexed, queued = _stored(driver, o.id)
    assert np.array_equal(exact, further) and np.array_equal(indexed, o.semantic) and queued
    assert store.index_embeddings(spec.map_id) == 1
    exact, indexed, queued = _stored(driver, o.id)
    assert np.array_equal(exact, further) and np.array_equal(indexed, further) and not queued
    assert np.array_equal(store.load_state(spec.map_id).objects[0].semantic, further)


def _ranked(driver, spec, q: np.ndarray, top_k: int, as_of: int | None = None) -> tuple[list, list]:
    """(index path rows, exact scan rows) of the text query for the unit vector ``q``."""
    params = {"map_id": spec.map_id, "vector": q.astype(np.float64).tolist(), "top_k": top_k, "as_of": as_of}
    with driver.session() as s:
        index = s.run(cypher.load("api/text_query_index"), fetch=500, **params).data()
        scan = s.run(cypher.load("api/text_query_scan"), **params).data()
    return index, scan


def test_text_queries_rank_by_the_exact_embedding(store, spec, driver) -> None:
    d0 = _first_frame(spec)
    store.commit_frame(spec.map_id, d0)
    a, b = d0.objects[0], d0.objects[1]
    rng = np.random.default_rng(0)
    q = _unit(rng.standard_normal(spec.semantic_dim).astype(np.float32))
    # a's indexed copy is nearer to q than b, its exact embedding (drifted by less than the refresh cosine)
    # is farther: the index proposes a first, the exact re-score must put b first.
    a_indexed = _towards(q, a.semantic, 0.905)
    a_exact = _towards(q, a.semantic, 0.895)
    b_exact = _towards(q, b.semantic, 0.9)
    assert float(a_indexed @ a_exact) > EMBEDDING_REFRESH_COSINE
    store.commit_frame(spec.map_id, _update(d0, 1, **{a.id: a_indexed, b.id: b_exact}))
    store.index_embeddings(spec.map_id)
    store.commit_frame(spec.map_id, _update(d0, 2, **{a.id: a_exact}))
    assert np.array_equal(_stored(driver, a.id)[1], a_indexed)
    for rows in _ranked(driver, spec, q, 2):
        assert [r["id"] for r in rows] == [b.id, a.id]
        assert 2 * rows[0]["score"] - 1 == pytest.approx(0.9, abs=1e-5)
        assert 2 * rows[1]["score"] - 1 == pytest.approx(0.895, abs=1e-5)


def test_queued_objects_are_found_before_their_copy_is_written(store, spec, driver) -> None:
    d0 = _first_frame(spec)
    store.commit_frame(spec.map_id, d0)
    store.index_embeddings(spec.map_id)
    b = d0.objects[1]
    q = _unit(np.random.default_rng(1).standard_normal(spec.semantic_dim).astype(np.float32))
    # b moves close to q: queued (drifted), its indexed copy still the old, far one; a new object c is nearer
    # still and has no copy at all. Both must come first, with exact scores, before any index_embeddings.
    b_exact = _towards(q, b.semantic, 0.8)
    c = d0.objects[2]
    c = replace(
        c, id=f"{spec.map_id}:O3", first_frame=1, last_frame=1, semantic=_towards(q, c.semantic, 0.85)
    )
    d1 = FrameDelta(
        frame=replace(d0.frame, frame_idx=1),
        segments=(),
        created=(c.id,),
        objects=(replace(b, semantic=b_exact, last_frame=1), c),
    )
    assert store.commit_frame(spec.map_id, d1).embeddings_queued == 2
    assert _stored(driver, c.id)[1:] == (None, True)
    for rows in _ranked(driver, spec, q, 2):
        assert [r["id"] for r in rows] == [c.id, b.id]
        assert 2 * rows[0]["score"] - 1 == pytest.approx(0.85, abs=1e-5)
        assert 2 * rows[1]["score"] - 1 == pytest.approx(0.8, abs=1e-5)
    # The alive-at filter applies to the queued objects too: as of frame 0, c did not exist yet.
    assert [r["id"] for r in _ranked(driver, spec, q, 5, as_of=0)[0]][:1] == [b.id]
    store.index_embeddings(spec.map_id)
    assert [r["id"] for r in _ranked(driver, spec, q, 2)[0]] == [c.id, b.id]


def test_a_vector_index_of_an_older_schema_is_refused(store, spec, driver) -> None:
    # A database made before schema 2 indexed the exact embedding: its maps must be rebuilt, not migrated.
    with driver.session() as s:
        s.run("DROP INDEX object_embedding IF EXISTS").consume()
        s.run(
            "CREATE VECTOR INDEX object_embedding FOR (o:Object) ON (o.embedding) OPTIONS {indexConfig: "
            "{`vector.dimensions`: $dim, `vector.similarity_function`: 'cosine'}}",
            dim=spec.semantic_dim,
        ).consume()
    try:
        with pytest.raises(Conflict, match="older schema; rebuild its maps"):
            store.apply_schema(spec.semantic_dim)
    finally:
        with driver.session() as s:
            s.run("DROP INDEX object_embedding IF EXISTS").consume()
        store.apply_schema(spec.semantic_dim)
    with driver.session() as s:
        idx = s.run(cypher.load("schema/show_vector_index"), name=VECTOR_INDEX).single()
    assert list(idx["properties"]) == [VECTOR_PROPERTY] and int(idx["dim"]) == spec.semantic_dim
