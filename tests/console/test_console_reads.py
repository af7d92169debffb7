"""The reads behind the console: scene thinning and boxes, and its four endpoints against a real Neo4j."""

from __future__ import annotations

import base64
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.console.scene import oriented_boxes, thin_clouds
from tests.api.conftest import FakeTextEncoder, make_settings
from tests.console.conftest import VOXEL, ConsoleMap, ensure_bundle


def test_thin_clouds_keeps_a_map_within_budget_and_the_same_cells_whatever_else_is_in_it() -> None:
    rng = np.random.default_rng(3)
    big = np.unique(rng.integers(-300, 300, size=(40_000, 3)), axis=0).astype(np.int32)
    small = np.unique(rng.integers(0, 5, size=(40, 3)), axis=0).astype(np.int32)
    assert [len(c) for c in thin_clouds([big, small], budget=len(big) + len(small))] == [len(big), len(small)]
    thinned = thin_clouds([big, small], budget=4000)
    assert sum(map(len, thinned)) <= 4000
    assert 1000 <= len(thinned[0]) <= 4000 and 8 <= len(thinned[1]) <= 16  # each keeps half its share or more
    as_rows = {tuple(r) for r in big}
    assert all(tuple(r) in as_rows for r in thinned[0])
    # Consistent hashing: the big object keeps the same cells when the rest of the map changes.
    alone = thin_clouds([big, small, small + 100], budget=4000)[0]
    assert {tuple(r) for r in alone} == {tuple(r) for r in thinned[0]}


def test_oriented_boxes_find_the_yaw_and_sides_of_a_rotated_block() -> None:
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-0.25, 0.25, 11), [0.0, 0.3]), -1).reshape(
        -1, 3
    )
    yaw = 0.5
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    pts = g @ rot.T + [2.0, -1.0, 0.5]
    square = np.stack(np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 5), [0.0]), -1).reshape(-1, 3)
    centres, sizes, yaws = oriented_boxes(np.concatenate([pts, square]), np.array([0, len(pts)]))
    assert np.allclose(centres[0], [2.0, -1.0, 0.65], atol=1e-5)
    assert np.allclose(sizes[0], [2.0, 0.5, 0.3], atol=1e-5)
    assert abs(np.sin(yaws[0] - yaw)) < 1e-6
    assert yaws[1] == 0.0 and np.allclose(sizes[1], [1.0, 1.0, 0.0], atol=1e-6)  # no principal axis


@pytest.fixture
def api(driver: Any, tmp_path: Path) -> Iterator[TestClient]:
    from service.api.app import create_app

    app = create_app(
        make_settings(tmp_path), driver=driver, text_encoder_factory=lambda name: FakeTextEncoder()
    )
    with TestClient(app) as c:
        yield c


def _points(scene: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(scene["points"]), dtype="<f4").reshape(-1, 3)


@pytest.mark.neo4j
def test_scene_now_and_as_of_a_frame(api: TestClient, console_map: ConsoleMap) -> None:
    m = console_map
    now = api.get(f"/maps/{m.map_id}/scene").json()
    assert [o["id"] for o in now["objects"]] == [m.table, m.mug, m.chair, m.lamp]
    assert now["as_of"] is None and now["voxel_size"] == VOXEL
    pts = _points(now)
    assert (
        len(pts)
        == sum(o["n_points"] for o in now["objects"])
        == now["n_voxels"]
        == 720 + 64 + 27 + 1152 + 270
    )
    table = now["objects"][0]
    # The table is a block of 20 x 12 x 3 cells from cell (-10, -6, 12): its points are the cell centres.
    assert np.allclose(pts[:720].min(0), [-9.5 * VOXEL, -5.5 * VOXEL, 12.5 * VOXEL], atol=1e-6)
    assert np.allclose(table["obb"]["size"], [19 * VOXEL, 11 * VOXEL, 2 * VOXEL], atol=1e-5)
    assert table["obb"]["yaw"] == 0.0
    assert {(p["subject"], p["predicate"], p["object"]) for p in now["predicates"]} == {
        (m.mug, "STANDING_ON", m.table),
        (m.chair, "CLOSE_BY", m.table),
    }
    first = api.get(f"/maps/{m.map_id}/scene", params={"as_of": 0}).json()
    assert [o["id"] for o in first["objects"]] == [m.table, m.mug]
    assert [p["predicate"] for p in first["predicates"]] == ["STANDING_ON"]
    thinned = api.get(f"/maps/{m.map_id}/scene", params={"max_points": 1000}).json()
    assert len(_points(thinned)) <= 1000 and all(o["n_points"] >= 8 for o in thinned["objects"])


@pytest.mark.neo4j
def test_frames_status_and_similarity(api: TestClient, driver: Any, console_map: ConsoleMap) -> None:
    from service.store.writer import MapStore

    m = console_map
    frames = api.get(f"/maps/{m.map_id}/frames").json()["frames"]
    assert [f["frame_idx"] for f in frames] == [0, 1, 2] and len(frames[0]["pose"]) == 16
    assert [
        f["frame_idx"] for f in api.get(f"/maps/{m.map_id}/frames", params={"since": 0}).json()["frames"]
    ] == [
        1,
        2,
    ]
    status = api.get(f"/maps/{m.map_id}/status").json()
    assert status["last_frame"] == 2 and status["n_objects"] == 4 and status["lease_owner"] is None
    assert status["frames_per_s"] is None or status["frames_per_s"] > 0
    store = MapStore(driver)
    store.acquire_lease(m.map_id, "worker-under-test", ttl_s=30)
    try:
        held = api.get(f"/maps/{m.map_id}/status").json()
        assert held["lease_owner"] == "worker-under-test" and 0 < held["lease_expires_in_s"] <= 30
    finally:
        store.release_lease(m.map_id, "worker-under-test")
    sims = api.post(f"/maps/{m.map_id}/query/similarity", json={"text": "a mug"}).json()["scores"]
    assert [s["id"] for s in sims][:1] == [m.mug] and len(sims) == 4
    assert sims[0]["score"] == pytest.approx(1.0, abs=1e-4)
    early = api.post(f"/maps/{m.map_id}/query/similarity", json={"text": "a lamp", "as_of": 1}).json()[
        "scores"
    ]
    assert {s["id"] for s in early} == {m.table, m.mug, m.chair, m.mug_dup}  # no lamp before frame 2


@pytest.mark.neo4j
def test_console_reads_refuse_bad_input_and_unknown_maps(api: TestClient, console_map: ConsoleMap) -> None:
    assert api.get("/maps/no-such-map/scene").status_code == 404
    assert api.get("/maps/no-such-map/status").json()["error"] == "NotFound"
    r = api.get(f"/maps/{console_map.map_id}/scene", params={"as_of": -1})
    assert r.status_code == 422 and "as_of" in r.json()["detail"]
    r = api.post(f"/maps/{console_map.map_id}/query/similarity", json={"text": ""})
    assert r.status_code == 422


def test_console_page_and_assets_need_no_key_but_its_reads_do(driver: Any, tmp_path: Path) -> None:
    from service.api.app import create_app

    ensure_bundle()
    app = create_app(make_settings(tmp_path, open_reads=False), driver=driver)
    with TestClient(app) as c:
        home = c.get("/")
        assert home.status_code == 200 and 'href="/console"' in home.text
        page = c.get("/console")
        assert page.status_code == 200 and "default-src 'self'" in page.headers["content-security-policy"]
        assert 'data-testid="timeline"' in page.text
        assert c.get("/console/assets/build/console.js").headers["content-type"].startswith("text/javascript")
        assert c.get("/maps/x/scene").status_code == 401
