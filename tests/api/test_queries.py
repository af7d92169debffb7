"""Maps, objects, text queries, labelling, history, export and schema against a map committed by MapStore."""

from __future__ import annotations

import re

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.export import instance_colours
from service.store.reader import MapReader
from tests.api.conftest import VOXEL, FakeTextEncoder, make_settings


def test_text_query_ranks_the_expected_object_first(client, seeded, monkeypatch) -> None:
    r = client.post(f"/maps/{seeded.map_id}/query/text", json={"text": "a red mug", "top_k": 1})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["method"] == "exact_scan" and body["encoder"] == "test-encoder"  # a small map: exact
    assert [h["object"]["id"] for h in body["hits"]] == [seeded.mug]
    assert body["hits"][0]["score"] == pytest.approx(1.0, abs=1e-4)
    # Through the vector index (what maps above EXACT_SCAN_MAX objects use), asked for more neighbours than the
    # map holds so that the index, not the fallback, answers.
    monkeypatch.setattr("service.store.reader.EXACT_SCAN_MAX", 0)
    monkeypatch.setattr("service.store.reader.candidate_fetch", lambda n_map, n_all, top_k: 1000)
    monkeypatch.setattr(MapReader, "n_objects", lambda self, map_id: 100_000)
    body = client.post(f"/maps/{seeded.map_id}/query/text", json={"text": "a red mug", "top_k": 1}).json()
    assert body["method"] == "vector_index"
    assert [h["object"]["id"] for h in body["hits"]] == [seeded.mug]
    assert body["hits"][0]["score"] == pytest.approx(1.0, abs=1e-4)  # candidates are re-scored exactly
    assert body["hits"][0]["object"]["n_voxels"] == 3  # the summary comes with the ranking
    # top_k larger than the map's alive objects: the index keeps too few, the exact scan answers, same order.
    r = client.post(f"/maps/{seeded.map_id}/query/text", json={"text": "chair", "top_k": 6})
    assert r.json()["method"] == "exact_scan"
    hits = r.json()["hits"]
    assert hits[0]["object"]["id"] == seeded.chair and hits[0]["score"] == pytest.approx(1.0, abs=1e-4)
    assert len(hits) == 4 and seeded.mug_dup not in [
        h["object"]["id"] for h in hits
    ]  # retired: not alive now
    assert all(hits[i]["score"] >= hits[i + 1]["score"] for i in range(3))


def test_candidate_fetch_scales_with_the_maps_share_of_the_index() -> None:
    from service.store.reader import EXACT_SCAN_MAX, MIN_FETCH, candidate_fetch

    assert candidate_fetch(EXACT_SCAN_MAX, 10 * EXACT_SCAN_MAX, 5) is None  # small map: exact scan
    assert candidate_fetch(10_000, 10_000, 5) == MIN_FETCH  # the only map: 4 * 5 = 20 < 40
    assert candidate_fetch(10_000, 80_000, 5) == 160  # one map of eight: 4 * 5 * 8
    assert candidate_fetch(10_000, 80_000, 50) == 1600
    assert candidate_fetch(1_000, 80_000, 5) is None  # 1,600 neighbours for a 1,000-object map: scan it
    assert candidate_fetch(20_000, 40_000_000, 5) is None  # past MAX_FETCH: scan


def test_text_query_as_of_uses_the_map_of_that_frame(client, seeded) -> None:
    r = client.post(f"/maps/{seeded.map_id}/query/text", json={"text": "lamp", "top_k": 5, "as_of": 1})
    ids = [h["object"]["id"] for h in r.json()["hits"]]
    assert seeded.lamp not in ids  # created in frame 2
    assert ids[0] == seeded.mug_dup  # alive at frame 1 and the only one with some lamp in it
    assert set(ids) == {seeded.mug, seeded.table, seeded.chair, seeded.mug_dup}


def test_text_query_refuses_encoder_mismatch(driver, tmp_path, seeded) -> None:
    other = create_app(
        make_settings(tmp_path), driver=driver, text_encoder_factory=lambda n: FakeTextEncoder(name="clip")
    )
    small = create_app(
        make_settings(tmp_path), driver=driver, text_encoder_factory=lambda n: FakeTextEncoder(dim=8)
    )
    for app, needle in ((other, "'clip'"), (small, "8-d")):
        with TestClient(app) as c:
            r = c.post(f"/maps/{seeded.map_id}/query/text", json={"text": "mug"})
        assert r.status_code == 409, r.text
        assert needle in r.json()["detail"] and "test-encoder" in r.json()["detail"]


def test_text_query_bad_input(client, seeded) -> None:
    for body in ({"text": ""}, {"text": "mug", "top_k": 0}, {"text": "mug", "as_of": -1}, {"txt": "mug"}):
        r = client.post(f"/maps/{seeded.map_id}/query/text", json=body)
        assert r.status_code == 422 and r.json()["error"] == "InvalidInput"
    assert client.post("/maps/nope-map/query/text", json={"text": "mug"}).status_code == 404


def test_encoder_is_loaded_once_per_name(driver, tmp_path, seeded) -> None:
    made: list[str] = []

    encoders: list[FakeTextEncoder] = []

    def factory(name: str) -> FakeTextEncoder:
        made.append(name)
        encoders.append(FakeTextEncoder(name=name))
        return encoders[-1]

    app = create_app(make_settings(tmp_path), driver=driver, text_encoder_factory=factory)
    with TestClient(app) as c:
        for _ in range(3):
            assert c.post(f"/maps/{seeded.map_id}/query/text", json={"text": "mug"}).status_code == 200
        assert encoders[0].calls == 1  # a repeated text is embedded once (the query-embedding cache)
        assert c.post(f"/maps/{seeded.map_id}/query/text", json={"text": "chair"}).status_code == 200
        assert encoders[0].calls == 2
    assert made == ["test-encoder"]


def test_warm_up_loads_each_encoder_of_the_maps_once(driver, runtime, map_id) -> None:
    from service.api.queries import warm_text_encoders
    from service.records import MapSpec
    from service.runtime import TextEncoders
    from service.store.writer import MapStore
    from tests.api.conftest import D, E

    store = MapStore(driver)
    store.apply_schema(E)
    shared, single = f"{map_id}-enc-a", f"{map_id}-enc-b"
    ids = {f"{map_id}-1": shared, f"{map_id}-2": single, f"{map_id}-3": shared, f"{map_id}-4": shared}
    for mid, enc in ids.items():
        store.ensure_map(MapSpec(map_id=mid, encoder=enc, semantic_dim=E, dense_dim=D, voxel_size=VOXEL))
    made: list[str] = []

    def factory(name: str) -> FakeTextEncoder:
        made.append(name)
        return FakeTextEncoder(name=name)

    try:
        with runtime.reader() as reader:
            names = reader.encoders()
            every = sorted({m.encoder for m in reader.list_maps()})
            warmed = warm_text_encoders(reader, TextEncoders(factory=factory))
        assert names == every  # each encoder of the database's maps, once, sorted
        assert [n for n in names if n.startswith(map_id)] == [shared, single]
        assert warmed == made == names
    finally:
        for mid in ids:
            store.delete_map(mid, force=True)


def test_label_query(client, seeded) -> None:
    r = client.post(f"/maps/{seeded.map_id}/query/label", json={"labels": ["table", "mug", "lamp", "chair"]})
    assert r.status_code == 200, r.text
    got = {o["object_id"]: o["label"] for o in r.json()["objects"]}
    assert got == {seeded.mug: "mug", seeded.table: "table", seeded.chair: "chair", seeded.lamp: "lamp"}
    r = client.post(f"/maps/{seeded.map_id}/query/label", json={"label_set": "nyu40"})
    assert r.status_code == 200 and len(r.json()["labels"]) == 40
    assert {o["object_id"]: o["label"] for o in r.json()["objects"]}[seeded.table] == "table"
    assert client.post(f"/maps/{seeded.map_id}/query/label", json={}).status_code == 422
    assert client.post(f"/maps/{seeded.map_id}/query/label", json={"label_set": "coco"}).status_code == 422


def test_objects_list_and_filters(client, seeded) -> None:
    base = f"/maps/{seeded.map_id}/objects"
    ids = [o["id"] for o in client.get(base).json()["objects"]]
    assert ids == [seeded.mug, seeded.table, seeded.chair, seeded.lamp]
    with_retired = [o["id"] for o in client.get(base, params={"include_retired": True}).json()["objects"]]
    assert seeded.mug_dup in with_retired
    box = client.get(base, params={"box_min": "0,-1,0", "box_max": "2,1,1"}).json()["objects"]
    assert [o["id"] for o in box] == [seeded.mug, seeded.table]
    near = client.get(base, params={"near": "1,0,0.5", "radius": 0.35}).json()["objects"]
    assert [o["id"] for o in near] == [seeded.table, seeded.mug]
    assert near[0]["distance"] == pytest.approx(0.1, abs=1e-5)
    as_of0 = client.get(base, params={"as_of": 0}).json()
    assert as_of0["as_of"] == 0 and [o["id"] for o in as_of0["objects"]] == [seeded.mug, seeded.table]
    as_of1 = [o["id"] for o in client.get(base, params={"as_of": 1}).json()["objects"]]
    assert as_of1 == [seeded.mug, seeded.table, seeded.chair, seeded.mug_dup]
    future = client.get(base, params={"as_of": 10**6})
    assert future.status_code == 422 and "past the last committed frame" in future.json()["detail"]
    near1 = client.get(base, params={"as_of": 1, "near": "1,0,0.8", "radius": 0.1}).json()["objects"]
    assert [o["id"] for o in near1] == [seeded.mug, seeded.mug_dup]
    for bad in (
        {"box_min": "0,0"},
        {"box_min": "0,0,0"},
        {"near": "0,0,0"},
        {"box_min": "1,1,1", "box_max": "0,0,0"},
    ):
        r = client.get(base, params=bad)
        assert r.status_code == 422 and r.json()["detail"], bad
    assert client.get("/maps/nope-map/objects").status_code == 404


def test_object_detail(client, seeded) -> None:
    r = client.get(f"/objects/{seeded.mug}")
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["map_id"] == seeded.map_id and d["n_obs"] == 2
    assert d["geometry"]["extent"] == pytest.approx([0.2, 0.2, 0.2], abs=1e-5)
    assert d["geometry"]["n_voxels"] == 3 and d["geometry"]["voxel_size"] == VOXEL
    assert d["features"] == {"encoder": "test-encoder", "embedding_dim": 384, "dense_dim": 16, "weight": 2.0}
    assert d["relations"] == [
        {"predicate": "STANDING_ON", "direction": "out", "other": seeded.table, "score": pytest.approx(0.9),
         "source": "rules", "first_frame": 0, "last_frame": 0, "retired_frame": None}
    ]  # fmt: skip
    assert d["merged_from"] == [{"object_id": seeded.mug_dup, "frame": 2}] and d["merged_into"] is None
    assert [o["frame_idx"] for o in d["observations"]] == [0, 2]
    dup = client.get(f"/objects/{seeded.mug_dup}").json()
    assert dup["merged_into"] == {"object_id": seeded.mug, "frame": 2} and dup["retired_frame"] == 2
    table = client.get(f"/objects/{seeded.table}").json()
    assert table["relations"][0]["direction"] == "in" and table["relations"][0]["other"] == seeded.mug
    assert client.get(f"/objects/{seeded.map_id}:O99").status_code == 404


def test_history(client, seeded) -> None:
    r = client.get(f"/maps/{seeded.map_id}/frames/2/changes")
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["created"] == [seeded.lamp] and c["merged"] == [{"absorbed": seeded.mug_dup, "into": seeded.mug}]
    assert sorted(c["updated"]) == sorted([seeded.mug, seeded.mug_dup])
    c0 = client.get(f"/maps/{seeded.map_id}/frames/0/changes").json()
    assert c0["predicates_added"] == [
        {
            "subject": seeded.mug,
            "predicate": "STANDING_ON",
            "object": seeded.table,
            "score": pytest.approx(0.9),
            "source": "rules",
        }
    ]
    assert client.get(f"/maps/{seeded.map_id}/frames/7/changes").status_code == 404
    ln = client.get(f"/objects/{seeded.mug}/lineage").json()
    assert [(o["frame_idx"], o["via"]) for o in ln["observations"]] == [
        (0, seeded.mug),
        (1, seeded.mug_dup),
        (2, seeded.mug),
    ]
    assert ln["absorbed"] == [{"absorbed": seeded.mug_dup, "into": seeded.mug, "frame": 2}]
    dup = client.get(f"/objects/{seeded.mug_dup}/lineage").json()
    assert dup["merged_into"] == {"absorbed": seeded.mug_dup, "into": seeded.mug, "frame": 2}


def test_as_of_on_a_map_without_object_versions_is_refused_not_partial(driver, client, seeded) -> None:
    m = seeded.map_id
    before = client.get(f"/maps/{m}/objects", params={"as_of": 1}).json()["objects"]
    assert [o["id"] for o in before] == [seeded.mug, seeded.table, seeded.chair, seeded.mug_dup]
    # As a map written before commits kept :ObjectVersion nodes: the mug and its duplicate changed in frame 2,
    # so frame 1's state of them is nowhere; the listing used to leave both out without a word.
    with driver.session() as s:
        s.run("MATCH (v:ObjectVersion {map_id: $m}) DELETE v", m=m).consume()
    for r in (
        client.get(f"/maps/{m}/objects", params={"as_of": 1}),
        client.post(f"/maps/{m}/query/text", json={"text": "mug", "as_of": 1}),
    ):
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert (
            f"no state as of frame 1 for 2 objects changed after it ({seeded.mug}, {seeded.mug_dup})"
            in detail
        )
        assert "ssg map" in detail
    now = client.get(f"/maps/{m}/objects").json()["objects"]
    last = client.get(f"/maps/{m}/objects", params={"as_of": 2}).json()["objects"]
    assert [o["id"] for o in last] == [o["id"] for o in now] and len(now) == 4  # nothing changed after 2


def test_maps_and_export(client, seeded) -> None:
    maps = client.get("/maps").json()["maps"]
    mine = next(m for m in maps if m["map_id"] == seeded.map_id)
    assert mine["last_frame"] == 2 and mine["n_objects"] == 4
    exp = client.get(f"/maps/{seeded.map_id}/export.json").json()
    assert [o["id"] for o in exp["objects"]] == [seeded.mug, seeded.table, seeded.chair, seeded.lamp]
    assert [len(o["voxels"]) for o in exp["objects"]] == [3, 6, 4, 5]
    assert exp["predicates"][0]["predicate"] == "STANDING_ON"
    r = client.get(f"/maps/{seeded.map_id}/export.ply")
    assert r.status_code == 200
    header, _, body = r.content.partition(b"end_header\n")
    assert int(re.search(rb"element vertex (\d+)", header).group(1)) == 18
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("r", "u1"),
            ("g", "u1"),
            ("b", "u1"),
            ("inst", "<i4"),
            ("label", "<i4"),
        ]
    )
    pts = np.frombuffer(body, dtype=dtype)
    # instance is the object's number: O3 was merged into O0, so 0, 1, 2 and 4 are left.
    assert np.bincount(pts["inst"]).tolist() == [3, 6, 4, 0, 5]
    mug = pts[pts["inst"] == 0]
    cell = np.floor(np.array([1.02, 0.0, 0.8]) / VOXEL)
    np.testing.assert_allclose([mug["x"][0], mug["y"][0], mug["z"][0]], (cell + 0.5) * VOXEL, atol=1e-5)
    colours = instance_colours(5)
    assert (mug["r"][0], mug["g"][0], mug["b"][0]) == tuple(colours[0])
    lamp = pts[pts["inst"] == 4]
    assert (lamp["r"][0], lamp["g"][0], lamp["b"][0]) == tuple(colours[4])
    assert len({tuple(c) for c in colours}) == 5


def test_ready_and_metrics(client, seeded) -> None:
    assert client.get("/ready").json() == {"status": "ready"}
    client.get(f"/maps/{seeded.map_id}")
    text = client.get("/metrics").text
    assert (
        'ssg_http_request_duration_seconds_count{method="GET",route="/maps/{map_id}",status="200"} 1.0'
        in text
    )
    assert f'ssg_frames_committed{{map_id="{seeded.map_id}"}} 3.0' in text
    assert "ssg_worker_lag_frames" in text


def test_unknown_route_is_a_json_404(client) -> None:
    r = client.get("/no/such/route")
    assert r.status_code == 404 and r.json()["error"] == "NotFound"
