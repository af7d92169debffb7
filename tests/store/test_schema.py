"""apply_schema: idempotent, versioned, and refusing a vector index of another dimension."""

from __future__ import annotations

import pytest

from service.errors import Conflict, InvalidInput
from service.store.schema import SCHEMA_VERSION


def _schema(driver) -> tuple[list[tuple[str, str]], list[tuple[str, str, int | None]]]:
    with driver.session() as s:
        cons = sorted((r["name"], r["type"]) for r in s.run("SHOW CONSTRAINTS YIELD name, type"))
        idx = sorted(
            (r["name"], r["type"], r["dim"])
            for r in s.run(
                "SHOW INDEXES YIELD name, type, options "
                "RETURN name, type, options.indexConfig.`vector.dimensions` AS dim"
            )
        )
    return cons, idx


def test_reapplying_the_schema_is_harmless(store, driver) -> None:
    before = _schema(driver)
    store.apply_schema(384)
    store.apply_schema(384)
    assert _schema(driver) == before
    cons, idx = before
    names = {n for n, _ in cons}
    assert {"map_id_unique", "frame_uid_unique", "segment_id_unique", "object_id_unique"} <= names
    assert ("object_embedding", "VECTOR", 384) in idx
    assert ("object_centroid", "POINT", None) in idx
    with driver.session() as s:
        rows = s.run("MATCH (v:SchemaVersion) RETURN v.version AS version, v.embedding_dim AS dim").data()
    assert rows == [{"version": SCHEMA_VERSION, "dim": 384}]


def test_vector_index_of_another_dimension_is_a_conflict(store, driver) -> None:
    before = _schema(driver)
    with pytest.raises(Conflict, match="has dimension 384, but the configured encoder gives 512-d"):
        store.apply_schema(512)
    assert _schema(driver) == before


def test_bad_dimension_is_invalid(store) -> None:
    with pytest.raises(InvalidInput, match=r"1\.\.4096"):
        store.apply_schema(0)
