"""GET /schema describes the model for agents, and every example query in cypher/examples runs."""

from __future__ import annotations

from service.api.schema import examples, model_document, parse_model


def _example_params(name: str, seeded) -> dict[str, object]:
    values = {"map_id": seeded.map_id, "object_id": seeded.mug, "n": 1, "x": 1.0, "y": 0.0, "z": 0.6}
    ex = next(e for e in examples() if e.name == name)
    return {p: values[p] for p in ex.params}


def test_schema_lists_labels_properties_units_and_examples(client, seeded) -> None:
    r = client.get("/schema")
    assert r.status_code == 200, r.text
    s = r.json()
    labels = {lab["label"]: lab for lab in s["labels"]}
    assert {"Map", "Frame", "Segment", "Object"} <= set(labels)
    obj = {p["name"]: p for p in labels["Object"]["properties"]}
    assert "cartesian-3d" in obj["centroid"]["meaning"]
    assert obj["centroid"]["types"] == ["POINT"]  # from live introspection
    assert obj["embedding"]["meaning"] and labels["Object"]["key"].startswith("id")
    assert {p["name"]: p for p in labels["Map"]["properties"]}["voxel_size"]["meaning"] == "m"
    frame = {p["name"]: p for p in labels["Frame"]["properties"]}
    assert frame["t"]["meaning"] == "s"
    rels = {t["type"]: t for t in s["relationship_types"]}
    assert {"STANDING_ON", "MERGED_INTO", "ASSIGNED_TO", "OBSERVED_IN", "NEXT"} <= set(rels)
    assert {p["name"] for p in rels["STANDING_ON"]["properties"]} >= {"score", "source", "first_frame"}
    assert any(i.startswith("object_embedding") for i in s["indexes"])
    assert "db.index.vector.queryNodes" in s["allowed_procedures"]
    assert len(s["examples"]) >= 8 and all(e["description"] for e in s["examples"])
    assert s["model"] == model_document()


def test_every_example_query_runs_through_the_guard(client, seeded) -> None:
    ran = {}
    for ex in examples():
        r = client.post("/cypher", json={"query": ex.query, "params": _example_params(ex.name, seeded)})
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


def test_model_parser_reads_property_meanings() -> None:
    labels, keys, rels = parse_model(model_document())
    assert keys["Object"].startswith("id")
    assert labels["Map"]["voxel_size"] == "m"
    assert labels["Segment"]["bbox_min"] == labels["Segment"]["bbox_max"] != ""
    assert "NEXT" in rels and "FIRST_FRAME" in rels
