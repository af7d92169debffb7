"""``POST /cypher`` with ``embed``: texts bound to their embeddings in the map's encoder, ranked in Cypher."""

from __future__ import annotations

import pytest

RANK = (
    "MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL "
    "RETURN o.id AS id, vector.similarity.cosine(o.embedding, $q) AS score ORDER BY score DESC, id"
)


def test_embed_binds_the_text_embedding_and_cosine_is_one_plus_cos_over_two(client, seeded) -> None:
    r = client.post(
        "/cypher", json={"query": RANK, "params": {"map_id": seeded.map_id}, "embed": {"q": "a red mug"}}
    )
    assert r.status_code == 200, r.text
    rows = r.json()["rows"]
    # The fake encoder puts "a red mug" on the mug's concept vector: cos 1 -> 1.0; the others are orthogonal
    # to it (cos 0), which vector.similarity.cosine reports as (1 + 0) / 2 = 0.5.
    assert rows[0] == [seeded.mug, pytest.approx(1.0, abs=1e-5)]
    assert sorted(row[0] for row in rows[1:]) == sorted([seeded.table, seeded.chair, seeded.lamp])
    assert all(row[1] == pytest.approx(0.5, abs=1e-5) for row in rows[1:])


def test_embed_opposite_vector_scores_zero_and_explicit_map_field(client, seeded) -> None:
    q = "RETURN vector.similarity.cosine($q, [x IN $q | -x]) AS opposite, size($q) AS dim"
    r = client.post("/cypher", json={"query": q, "embed": {"q": "chair"}, "map": seeded.map_id})
    assert r.status_code == 200, r.text
    assert r.json()["rows"] == [[pytest.approx(0.0, abs=1e-6), 384]]


def test_embed_refusals(client, seeded) -> None:
    def post(body: dict) -> tuple[int, str]:
        r = client.post("/cypher", json={"query": "RETURN $q AS q", **body})
        return r.status_code, r.json().get("detail", "")

    status, detail = post({"embed": {"q": "mug"}})
    assert status == 422 and "params.map_id" in detail
    status, detail = post({"embed": {"q": "mug"}, "params": {"map_id": seeded.map_id, "q": 1}})
    assert status == 422 and "['q']" in detail
    status, _ = post({"embed": {"q": "mug"}, "map": "no-such-map"})
    assert status == 404
    status, _ = post({"embed": {"bad name": "mug"}, "map": seeded.map_id})
    assert status == 422
    status, _ = post({"embed": {f"q{i}": "mug" for i in range(9)}, "map": seeded.map_id})
    assert status == 422
    status, _ = post({"embed": {"q": ""}, "map": seeded.map_id})
    assert status == 422


def test_embed_keeps_the_guard(client, seeded) -> None:
    r = client.post(
        "/cypher",
        json={"query": "MATCH (o:Object) SET o.x = $q RETURN 1", "embed": {"q": "mug"}, "map": seeded.map_id},
    )
    assert r.status_code == 400 and r.json()["error"] == "QueryRefused"


def test_objects_carry_labels_kind_and_size_and_answer_what_is_on_the_table(client, seeded) -> None:
    objs = client.get(f"/maps/{seeded.map_id}/objects").json()["objects"]
    mug = next(o for o in objs if o["id"] == seeded.mug)
    assert (mug["label"], mug["label_score"], mug["kind"], mug["vocabulary"]) == (
        "mug",
        1.0,
        "object",
        "custom",
    )
    assert [x["label"] for x in mug["labels"]] == ["mug", "table", "chair"]
    assert mug["size"] == pytest.approx([0.2, 0.2, 0.2], abs=1e-5) and mug["height"] == pytest.approx(
        0.2, abs=1e-5
    )
    assert mug["top"] == pytest.approx(0.9, abs=1e-5) and mug["bottom"] == pytest.approx(0.7, abs=1e-5)
    detail = client.get(f"/objects/{seeded.table}").json()
    assert detail["label"] == "table" and detail["kind"] == "object"
    q = (
        "MATCH (x:Object {map_id: $map_id})-[r:STANDING_ON|LYING_ON|INSIDE]->(t:Object {map_id: $map_id}) "
        "WHERE t.label = 'table' AND x.retired_frame IS NULL AND r.retired_frame IS NULL "
        "RETURN x.id, x.label, type(r), t.id"
    )
    rows = client.post("/cypher", json={"query": q, "params": {"map_id": seeded.map_id}}).json()["rows"]
    assert rows == [[seeded.mug, "mug", "STANDING_ON", seeded.table]]


def test_frame_position_is_the_camera_centre_as_a_point(client, seeded) -> None:
    q = (
        "MATCH (f:Frame {map_id: $map_id}) RETURN f.idx, f.position.x, f.position.y, f.position.z, "
        "f.position = point({x: f.pose[3], y: f.pose[7], z: f.pose[11]}) ORDER BY f.idx"
    )
    rows = client.post("/cypher", json={"query": q, "params": {"map_id": seeded.map_id}}).json()["rows"]
    assert rows == [[0, 0.0, 0.0, 0.0, True], [1, 0.1, 0.0, 0.0, True], [2, 0.2, 0.0, 0.0, True]]
