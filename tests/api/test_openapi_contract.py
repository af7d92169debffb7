"""The OpenAPI documents auth and errors as they are; listings page with totals, in natural id order."""

from __future__ import annotations

import numpy as np

from service.records import FrameDelta
from tests.api.conftest import E, _info, _obj, segment_of


def test_openapi_has_the_api_key_scheme_and_the_real_error_body(client) -> None:
    spec = client.get("/openapi.json").json()
    scheme = spec["components"]["securitySchemes"]["APIKey"]
    assert (
        scheme["type"] == "http" and scheme["scheme"] == "bearer" and "ssg keys add" in scheme["description"]
    )
    assert not [
        k for k in spec["components"]["schemas"] if "ValidationError" in k
    ]  # FastAPI's 422 is not ours
    ops = [(m.upper(), path, op) for path, item in spec["paths"].items() for m, op in item.items()]
    assert len(ops) >= 20
    for method, path, op in ops:
        for status, resp in op["responses"].items():
            if status.startswith(("4", "5")):
                ref = resp["content"]["application/json"]["schema"]["$ref"]
                assert ref == "#/components/schemas/ErrorBody", (method, path, status)
        if path not in ("/health", "/ready"):
            assert op["security"] == [{"APIKey": []}], (method, path)
            assert "401" in op["responses"], (method, path)
    by = {(m, p): op for m, p, op in ops}
    assert "403" in by[("POST", "/maps/{map_id}/frames")]["responses"]
    assert "403" in by[("GET", "/admin/keys")]["responses"]
    assert {"404", "422"} <= set(by[("GET", "/maps/{map_id}/objects")]["responses"])
    listing = spec["components"]["schemas"]["ObjectsPublic"]
    assert {"count", "total", "skip", "limit"} <= set(listing["required"])


def test_error_bodies_are_what_the_openapi_says(client, auth, seeded) -> None:
    closed = client.app.state
    closed.open_reads = False
    try:
        r401 = client.get("/maps")
        r403 = client.get("/admin/keys", headers=auth["read"])
    finally:
        closed.open_reads = True
    r404 = client.get("/maps/no-such-map")
    r422 = client.get(f"/maps/{seeded.map_id}/objects", params={"limit": 0})
    for r, status in ((r401, 401), (r403, 403), (r404, 404), (r422, 422)):
        assert r.status_code == status and set(r.json()) == {"error", "detail"}, (status, r.text)
    assert r422.json()["error"] == "InvalidInput" and "limit" in r422.json()["detail"]


def test_maps_list_and_map_have_the_same_fields(client, seeded) -> None:
    one = client.get(f"/maps/{seeded.map_id}").json()
    listed = next(m for m in client.get("/maps").json()["maps"] if m["map_id"] == seeded.map_id)
    assert listed == one
    assert one["semantic_dim"] == E and one["voxel_size"] == 0.05 and one["n_objects"] == 4


def test_listing_pages_with_a_total_in_natural_id_order(client, driver, map_id) -> None:
    from service.records import MapSpec
    from service.store.writer import MapStore

    store = MapStore(driver)
    store.apply_schema(E)
    store.ensure_map(
        MapSpec(map_id=map_id, encoder="test-encoder", semantic_dim=E, dense_dim=16, voxel_size=0.05)
    )
    emb = np.zeros(E, np.float32)
    emb[0] = 1.0
    objs = tuple(_obj(f"{map_id}:O{i}", 0, (0.3 * i, 0.0, 0.5), emb, 2) for i in range(12))
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(0),
            segments=tuple(segment_of(map_id, 0, j, o) for j, o in enumerate(objs)),
            created=tuple(o.id for o in objs),
            objects=objs,
        ),
    )
    ids = [o.id for o in objs]
    page = client.get(f"/maps/{map_id}/objects", params={"skip": 1, "limit": 10}).json()
    assert (page["count"], page["total"], page["skip"], page["limit"]) == (10, 12, 1, 10)
    assert [o["id"] for o in page["objects"]] == ids[1:11]  # O2 before O10
    last = client.get(f"/maps/{map_id}/objects", params={"skip": 10, "limit": 10}).json()
    assert [o["id"] for o in last["objects"]] == ids[10:] and last["total"] == 12
    box = client.get(
        f"/maps/{map_id}/objects", params={"box_min": "-1,-1,0", "box_max": "1.0,1,1", "limit": 2}
    ).json()
    assert box["total"] == 4 and [o["id"] for o in box["objects"]] == ids[:2]
    near = client.get(f"/maps/{map_id}/objects", params={"near": "1.5,0,0.5", "radius": 0.35}).json()
    assert near["total"] == 3 and [o["id"] for o in near["objects"]] == [ids[5], ids[4], ids[6]]
    as_of = client.get(f"/maps/{map_id}/objects", params={"as_of": 0, "skip": 9, "limit": 2}).json()
    assert as_of["total"] == 12 and [o["id"] for o in as_of["objects"]] == ids[9:11]
