"""GET /schema describes the model for agents (compact by default, full on request), and every example runs."""

from __future__ import annotations

import re

import pytest

from service.api.schema import COMPACT_MAX_CHARS, examples, model, model_document


def _example_params(name: str, seeded) -> dict[str, object]:
    values = {"map_id": seeded.map_id, "object_id": seeded.mug, "n": 1, "x": 1.0, "y": 0.0, "z": 0.6}
    ex = next(e for e in examples() if e.name == name)
    return {p: values[p] for p in ex.params}


def test_compact_schema_is_small_and_says_what_agents_need(client, seeded) -> None:
    r = client.get("/schema")
    assert r.status_code == 200, r.text
    assert len(r.text) <= COMPACT_MAX_CHARS == 6000
    s = r.json()
    assert s["form"] == "compact"
    labels = {lab["label"]: lab for lab in s["labels"]}
    assert list(labels) == ["Map", "Frame", "Segment", "Object"]  # SchemaVersion is internal
    obj = labels["Object"]["properties"]
    for line in (
        "centroid POINT m: cartesian-3d, point index object_centroid",
        "label STRING: best label of the map's vocabulary (ScanNet200)",
        "kind STRING: floor, wall, ceiling or object",
        "height FLOAT m: vertical extent",
    ):
        assert line in obj
    assert not any(p.startswith(("voxels ", "dense ", "thumbnail")) for p in obj)  # internal: full form only
    assert "position POINT m: camera centre, cartesian-3d" in labels["Frame"]["properties"]
    assert any(r.startswith("(:Object)-[:MERGED_INTO {frame}]->(:Object)") for r in s["relationships"])
    assert any("STANDING_ON" in r and "retired_frame" in r for r in s["relationships"])
    assert "o.first_frame <= $n" in s["as_of"]
    assert any("(1 + cos) / 2" in n and "embed" in n for n in s["notes"])
    assert [e["name"] for e in s["examples"]] == model()["compact_examples"] and len(s["examples"]) == 5
    assert s["limits"]["cypher_row_limit"] == 1000 and isinstance(s["limits"]["cypher_row_limit"], int)


def test_full_schema_documents_every_live_property_with_its_own_type(client, seeded) -> None:
    r = client.get("/schema", params={"full": "true"})
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["form"] == "full" and s["model"] == model_document()
    labels = {lab["label"]: {p["name"]: p for p in lab["properties"]} for lab in s["labels"]}
    assert labels["Segment"]["n_voxels"]["meaning"] == "voxel cells"
    assert labels["Object"]["voxels"]["type"] == "BYTES" and labels["Object"]["voxels"]["internal"]
    assert labels["Object"]["voxels"]["live_types"] == ["LIST<INTEGER>"]  # how Neo4j reports byte arrays
    assert labels["Object"]["centroid"] == {
        "name": "centroid",
        "type": "POINT",
        "unit": "m",
        "meaning": "cartesian-3d, point index object_centroid",
        "internal": False,
        "live_types": ["POINT"],
    }
    assert labels["Map"]["voxel_size"]["unit"] == "m" and labels["Frame"]["t"]["unit"] == "s"
    # Every property the seeded map's commits wrote (descriptions included) is declared, with its type.
    q = (
        "MATCH (n) WHERE n.map_id = $map_id OR (n:Map AND n.id = $map_id) UNWIND labels(n) AS label "
        "UNWIND keys(n) AS key RETURN DISTINCT label, key, valueType(n[key]) AS type"
    )
    written = client.post("/cypher", json={"query": q, "params": {"map_id": seeded.map_id}}).json()["rows"]
    assert len(written) > 40
    for label, key, vtype in written:
        vtype = vtype.replace(" NOT NULL", "")
        if label != "IndexPending" and vtype != "LIST<NOTHING>":  # an empty list has no element type
            declared = labels[label][key]["type"]
            assert vtype.replace(" NOT NULL", "") == (
                "LIST<INTEGER>" if declared == "BYTES" else declared
            ).replace("DATETIME", "ZONED DATETIME"), (label, key)
    rels = {t["type"]: t for t in s["relationship_types"]}
    assert {"STANDING_ON", "MERGED_INTO", "ASSIGNED_TO", "OBSERVED_IN", "NEXT", "FIRST_FRAME"} <= set(rels)
    assert {p["name"] for p in rels["STANDING_ON"]["properties"]} >= {"score", "source", "first_frame"}
    assert rels["OBSERVED_IN"]["pattern"] == "(:Segment)-[:OBSERVED_IN]->(:Frame)"
    assert "object_embedding (VECTOR on :Object(embedding_indexed))" in s["indexes"]
    assert not any("None" in i for i in s["indexes"])
    assert any(i.endswith("(LOOKUP on node labels)") for i in s["indexes"])
    assert any(i.endswith("(LOOKUP on relationship types)") for i in s["indexes"])
    assert "db.index.vector.queryNodes" in s["allowed_procedures"]
    assert len(s["examples"]) >= 10 and all(e["description"] for e in s["examples"])


def test_model_file_and_model_document_name_the_same_properties() -> None:
    doc = model_document()
    for label, spec in model()["labels"].items():
        section = re.search(rf"^### `:{label}`\n(.*?)(?=^### |^## )", doc, re.M | re.S)
        text = section.group(1) if section else doc
        missing = [n for n in spec["properties"] if f"`{n}`" not in text]
        assert missing == [], (label, missing)


def test_every_example_query_runs_through_the_guard(client, seeded) -> None:
    ran = {}
    for ex in examples():
        body = {"query": ex.query, "params": _example_params(ex.name, seeded), "embed": ex.embed}
        r = client.post("/cypher", json=body)
        assert r.status_code == 200, (ex.name, r.text)
        ran[ex.name] = r.json()["rows"]
    assert [row[0] for row in ran["objects_of_map"]] == [seeded.mug, seeded.table, seeded.chair, seeded.lamp]
    assert ran["object_by_id"][0][0] == seeded.mug
    assert [row[0] for row in ran["objects_near_point"]] == [seeded.table, seeded.mug]
    assert ran["relations_of_map"] == [[seeded.mug, "STANDING_ON", seeded.table, 0.9]]
    assert [row[0] for row in ran["objects_alive_as_of"]] == [
        seeded.mug,
        seeded.table,
        seeded.chair,
        seeded.mug_dup,
    ]
    assert ran["merges_of_map"] == [[seeded.mug_dup, seeded.mug, 2]]
    assert [row[0] for row in ran["observations_of_object"]] == [0, 2]
    # The mug's merged-away duplicate is retired; the others are orthogonal to it (cosine 0).
    assert {row[0] for row in ran["similar_objects"]} == {seeded.chair, seeded.lamp, seeded.table}
    assert all(abs(row[1]) < 1e-5 for row in ran["similar_objects"])
    assert all(row[0].startswith(seeded.map_id + ":") for row in ran["vector_index_neighbours"])
    assert [row[0] for row in ran["frames_of_map"]] == [0, 1, 2]
    assert ran["frames_of_map"][1][2] == pytest.approx([0.1, 0.0, 0.0])
    assert ran["on_the_table"] == [[seeded.table, "table", seeded.mug, "mug", "STANDING_ON"]]
    assert ran["objects_like_text"][0][:2] == [seeded.mug, "mug"]  # "a red mug": (1 + 1) / 2
    assert ran["objects_like_text"][0][2] == pytest.approx(1.0, abs=1e-5)
