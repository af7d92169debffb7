"""Best-view thumbnails: the crop, which view wins, how the store keeps them, and the endpoint that serves them."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.pipeline.thumbnails import MAX_BYTES, MAX_SIDE, BestViews, crop_jpeg
from service.records import BestView, Frame, FrameDelta
from tests.api.conftest import make_settings
from tests.console.conftest import ConsoleMap, _frame


def _noise(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_crop_is_a_jpeg_of_at_most_16_kb_and_192_pixels_even_for_pure_noise() -> None:
    jpeg = crop_jpeg(_noise(), (0, 0, 639, 479))
    assert jpeg[:3] == b"\xff\xd8\xff" and len(jpeg) <= MAX_BYTES == 16384
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert max(img.shape[:2]) <= MAX_SIDE


def test_crop_keeps_the_box_with_a_margin_and_its_colours() -> None:
    rgb = np.zeros((240, 320, 3), np.uint8)
    rgb[100:140, 50:90] = (250, 20, 20)  # a red square, 40 x 40 pixels
    img = cv2.imdecode(np.frombuffer(crop_jpeg(rgb, (50, 100, 89, 139)), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (50, 50)  # 40 pixels and 12 % on each side
    assert tuple(int(v) for v in img[25, 25]) == pytest.approx((20, 20, 250), abs=12)  # BGR red in the middle


def test_crop_refuses_an_empty_or_outside_box() -> None:
    with pytest.raises(ValueError, match="empty or outside"):
        crop_jpeg(_noise(10, 10), (5, 5, 4, 8))
    with pytest.raises(ValueError, match="empty or outside"):
        crop_jpeg(_noise(10, 10), (20, 0, 30, 5))


def _delta(map_id: str, frame: int, segs: list[tuple[str, float, tuple[int, int, int, int]]]) -> FrameDelta:
    from tests.console.conftest import _segment, _state

    cells = np.zeros((1, 3), np.int32)
    records = []
    for j, (oid, score, box) in enumerate(segs):
        seg = _segment(map_id, frame, j, _state(oid, frame, cells, np.ones(4, np.float32)))
        records.append(dataclasses.replace(seg, view_score=score, pixel_box=box))
    return FrameDelta(frame=_frame(frame), segments=tuple(records), created=(), objects=())


def test_best_views_replaces_a_crop_only_by_a_better_view() -> None:
    rgb = _noise(120, 160)
    frame = Frame(
        frame_idx=0,
        timestamp=0.0,
        rgb=rgb,
        depth=np.ones((120, 160), np.float32),
        K=np.eye(3),
        T_world_cam=np.eye(4),
    )
    views = BestViews({"m:O1": 0.5})
    kept = views.offer(frame, _delta("m", 3, [("m:O0", 0.3, (0, 0, 9, 9)), ("m:O0", 0.6, (10, 10, 29, 29)),
                                              ("m:O1", 0.4, (0, 0, 9, 9)), ("m:O2", 0.9, (0, 0, 500, 500))]))  # fmt: skip
    assert [(v.object_id, v.view_score, v.segment_id, v.frame_idx) for v in kept] == [
        ("m:O0", 0.6, "m:F3:S1", 3),
        ("m:O2", 0.9, "m:F3:S3", 3),  # a box reaching past the image is cut to it
    ]
    assert views.scores == {"m:O0": 0.6, "m:O1": 0.5, "m:O2": 0.9}
    assert views.offer(frame, _delta("m", 4, [("m:O0", 0.6, (0, 0, 9, 9))])) == []


@pytest.mark.neo4j
def test_the_store_keeps_the_best_view_for_the_lease_holder_and_the_api_serves_it(
    driver: Any, console_map: ConsoleMap, tmp_path: Path
) -> None:
    from service.api.app import create_app
    from service.store.writer import MapStore

    m = console_map
    store = MapStore(driver)
    small = crop_jpeg(_noise(60, 80, seed=1), (0, 0, 79, 59))
    other = crop_jpeg(_noise(60, 80, seed=2), (0, 0, 79, 59))
    store.acquire_lease(m.map_id, "thumb-test", ttl_s=30)
    try:
        assert (
            store.keep_thumbnails(
                m.map_id, [BestView(m.chair, small, 0.7, 1, "s1")], lease_owner="thumb-test"
            )
            == 1
        )
        assert (
            store.keep_thumbnails(
                m.map_id, [BestView(m.chair, other, 0.6, 2, "s2")], lease_owner="thumb-test"
            )
            == 0
        )
        assert (
            store.keep_thumbnails(m.map_id, [BestView(m.chair, other, 0.9, 2, "s2")], lease_owner="someone")
            == 0
        )
    finally:
        store.release_lease(m.map_id, "thumb-test")
    assert store.thumbnail_scores(m.map_id)[m.chair] == pytest.approx(0.7)
    app = create_app(make_settings(tmp_path), driver=driver)
    with TestClient(app) as c:
        r = c.get(f"/objects/{m.chair}/thumbnail.jpg")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content == small
        scene = c.get(f"/maps/{m.map_id}/scene").json()
        assert {o["id"]: o["has_thumbnail"] for o in scene["objects"]}[m.chair] is True
        assert {o["id"]: o["has_thumbnail"] for o in scene["objects"]}[m.lamp] is False
        missing = c.get(f"/objects/{m.lamp}/thumbnail.jpg")
        assert missing.status_code == 404 and "no thumbnail" in missing.json()["detail"]
        assert c.get(f"/objects/{m.map_id}:O99/thumbnail.jpg").status_code == 404
