"""Fixtures of the store tests: a MapStore on the session's Neo4j with the schema applied, and a fresh map."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from service.records import MapSpec
from service.store.writer import MapStore

# The database's vector index has one dimension for all maps; 384 is the offline preset's (all-MiniLM-L6-v2),
# so these tests share a database with the rest of the suite without a conflict.
EMBEDDING_DIM = 384
DENSE_DIM = 16


@pytest.fixture(scope="session")
def store(driver: object) -> MapStore:
    s = MapStore(driver)
    s.apply_schema(EMBEDDING_DIM)
    return s


@pytest.fixture
def spec(store: MapStore, map_id: str) -> Iterator[MapSpec]:
    """A fresh map in the store, deleted after the test."""
    sp = MapSpec(
        map_id=map_id,
        encoder="conse-minilm",
        semantic_dim=EMBEDDING_DIM,
        dense_dim=DENSE_DIM,
        voxel_size=0.05,
    )
    store.ensure_map(sp)
    yield sp
    store.delete_map(map_id, force=True)  # whatever lease the test left


@pytest.fixture
def fingerprint(driver: object) -> Callable[[str], list[tuple[object, ...]]]:
    """Every node and relationship of a map with all its properties, sorted: equal graphs, equal lists."""
    return lambda map_id: _fingerprint(driver, map_id)


def _fingerprint(driver: object, map_id: str) -> list[tuple[object, ...]]:
    with driver.session() as session:  # type: ignore[attr-defined]
        nodes = session.run(
            "MATCH (n) WHERE n.map_id = $m OR (n:Map AND n.id = $m) "
            "RETURN labels(n) AS l, properties(n) AS p",
            m=map_id,
        ).data()
        rels = session.run(
            "MATCH (a)-[r]->(b) WHERE a.map_id = $m OR (a:Map AND a.id = $m) "
            "RETURN type(r) AS t, properties(r) AS p, coalesce(a.id, a.uid) AS a, coalesce(b.id, b.uid) AS b",
            m=map_id,
        ).data()
    out = [("node", tuple(r["l"]), repr(sorted(r["p"].items()))) for r in nodes]
    out += [("rel", r["t"], r["a"], r["b"], repr(sorted(r["p"].items()))) for r in rels]
    return sorted(out)
