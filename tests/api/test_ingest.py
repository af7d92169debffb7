"""POST /maps/{id}/frames: validated frames land in the spool and come back through SpoolSource."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.spool import SpoolSource
from tests.api.conftest import make_settings

H, W = 24, 32
K = [[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]


def _pose(theta: float = 0.3) -> list[list[float]]:
    c, s = np.cos(theta), np.sin(theta)
    return [[c, -s, 0, 1.0], [s, c, 0, 2.0], [0, 0, 1, 0.5], [0, 0, 0, 1]]


def _png(arr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


def _npy(arr: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def _parts(rgb: bytes, depth: bytes, depth_name: str = "d.png", **form: object) -> dict[str, object]:
    """Multipart arguments of a TestClient post."""
    data = {"pose": json.dumps(_pose()), "intrinsics": json.dumps(K), "timestamp": "1.25", **form}
    return {
        "files": {
            "rgb": ("rgb.png", rgb, "image/png"),
            "depth": (depth_name, depth, "application/octet-stream"),
        },
        "data": data,
    }


@pytest.fixture
def writer(client, auth):
    """The test client carrying a write key."""
    client.headers.update(auth["write"])
    return client


@pytest.fixture
def rgb_depth() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (H, W, 3), dtype=np.uint8), rng.integers(0, 4000, (H, W), dtype=np.uint16)


def test_ingest_round_trip_png_and_npy(writer, tmp_path: Path, map_id: str, rgb_depth) -> None:
    rgb, depth_mm = rgb_depth
    r = writer.post(
        f"/maps/{map_id}/frames", **_parts(_png(rgb[:, :, ::-1]), _png(depth_mm), depth_scale="1000")
    )
    assert r.status_code == 202, r.text
    assert r.json() == {
        "map_id": map_id,
        "frame_idx": 0,
        "width": W,
        "height": H,
        "spooled": 1,
        "duplicate": False,
    }
    depth_m = (depth_mm / 1000.0).astype(np.float32)
    r = writer.post(f"/maps/{map_id}/frames", **_parts(_png(rgb[:, :, ::-1]), _npy(depth_m), "d.npy"))
    assert r.status_code == 202 and r.json()["frame_idx"] == 1
    frames = list(SpoolSource(tmp_path / "spool", map_id))
    assert [f.frame_idx for f in frames] == [0, 1]
    for f in frames:
        assert np.array_equal(f.rgb, rgb)  # decoded as RGB
        np.testing.assert_allclose(f.depth, depth_m, rtol=1e-6)
        np.testing.assert_allclose(f.T_world_cam, np.asarray(_pose()))
        np.testing.assert_allclose(f.K, np.asarray(K))
        assert f.timestamp == 1.25


def test_ingest_continues_after_the_maps_last_committed_frame(
    writer, tmp_path: Path, seeded, rgb_depth
) -> None:
    rgb, depth_mm = rgb_depth
    r = writer.post(f"/maps/{seeded.map_id}/frames", **_parts(_png(rgb), _png(depth_mm), depth_scale="1000"))
    assert r.status_code == 202 and r.json()["frame_idx"] == 3  # the seeded map has frames 0..2


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"pose": json.dumps([[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])}, "orthonormal"),
        ({"pose": json.dumps([[1, 0, 0], [0, 1, 0], [0, 0, 1]])}, "expected 4x4"),
        ({"pose": "[[1, 0, 0, NaN], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"}, "non-finite"),
        ({"pose": json.dumps([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])}, "reflection"),
        ({"pose": "not json"}, "not a JSON array"),
        ({"intrinsics": json.dumps([[0, 0, 16], [0, 30, 12], [0, 0, 1]])}, "focal"),
        ({"depth_scale": "0"}, "depth_scale"),
        ({"timestamp": "nan"}, "timestamp"),
    ],
)
def test_ingest_refuses_bad_parts(writer, map_id: str, rgb_depth, change, needle) -> None:
    rgb, depth_mm = rgb_depth
    parts = _parts(_png(rgb), _png(depth_mm), depth_scale="1000")
    parts["data"].update(change)
    r = writer.post(f"/maps/{map_id}/frames", **parts)
    assert r.status_code == 422, r.text
    assert needle in r.json()["detail"]


def test_ingest_refuses_bad_images(writer, map_id: str, rgb_depth) -> None:
    rgb, depth_mm = rgb_depth
    cases = [
        (_parts(b"garbage", _png(depth_mm), depth_scale="1000"), "rgb cannot be decoded"),
        (_parts(_png(rgb), _png(depth_mm[:10]), depth_scale="1000"), "same size"),
        (_parts(_png(rgb), _png((depth_mm // 16).astype(np.uint8)), depth_scale="1000"), "16-bit"),
        (_parts(_png(rgb), _npy(depth_mm.astype(np.float64)), "d.npy"), "float32"),
        (_parts(_png(rgb), b"xxxx", "d.bin"), "neither a PNG nor a .npy"),
        (_parts(_png(rgb), _png(depth_mm)), "depth_scale"),
    ]
    for parts, needle in cases:
        r = writer.post(f"/maps/{map_id}/frames", **parts)
        assert r.status_code == 422, r.text
        assert needle in r.json()["detail"], r.json()


def test_ingest_full_spool_is_429_with_retry_after(
    driver, tmp_path: Path, map_id: str, rgb_depth, auth
) -> None:
    rgb, depth_mm = rgb_depth
    app = create_app(make_settings(tmp_path, spool_max_frames=1), driver=driver)
    with TestClient(app, headers=auth["write"]) as c:
        assert (
            c.post(
                f"/maps/{map_id}/frames", **_parts(_png(rgb), _png(depth_mm), depth_scale="1000")
            ).status_code
            == 202
        )
        r = c.post(f"/maps/{map_id}/frames", **_parts(_png(rgb), _png(depth_mm), depth_scale="1000"))
    assert r.status_code == 429
    assert int(r.headers["Retry-After"]) >= 1
    assert r.json()["error"] == "Overloaded"


def test_ingest_upload_limit_is_413(driver, tmp_path: Path, map_id: str, auth) -> None:
    app = create_app(make_settings(tmp_path, max_upload_mb=0.01), driver=driver)
    big = np.zeros((200, 200), dtype=np.float32)
    with TestClient(app, headers=auth["write"]) as c:
        r = c.post(f"/maps/{map_id}/frames", **_parts(b"x" * 20_000, _npy(big), "d.npy"))
    assert r.status_code == 413
    assert "upload limit" in r.json()["detail"]


def test_ingest_chunked_upload_over_the_limit_is_413(driver, tmp_path: Path, map_id: str, auth) -> None:
    # No Content-Length: the limit is enforced while the body streams in.
    app = create_app(make_settings(tmp_path, max_upload_mb=0.01), driver=driver)

    def body():
        yield b'--xx\r\nContent-Disposition: form-data; name="rgb"; filename="a.png"\r\n\r\n'
        for _ in range(50):
            yield b"x" * 1000
        yield b"\r\n--xx--\r\n"

    headers = {**auth["write"], "content-type": "multipart/form-data; boundary=xx"}
    with TestClient(app) as c:
        r = c.post(f"/maps/{map_id}/frames", content=body(), headers=headers)
    assert r.status_code == 413 and r.json()["error"] == "PayloadTooLarge"


def test_a_retried_frame_with_its_idempotency_key_is_stored_once(
    writer, auth, tmp_path: Path, map_id: str, rgb_depth
) -> None:
    rgb, depth_mm = rgb_depth
    parts = _parts(_png(rgb[:, :, ::-1]), _png(depth_mm), depth_scale="1000")
    first = writer.post(f"/maps/{map_id}/frames", headers={"Idempotency-Key": "cam0-000001"}, **parts)
    again = writer.post(f"/maps/{map_id}/frames", headers={"Idempotency-Key": "cam0-000001"}, **parts)
    assert (first.status_code, again.status_code) == (202, 202)
    assert (first.json()["frame_idx"], first.json()["duplicate"]) == (0, False)
    assert (again.json()["frame_idx"], again.json()["duplicate"], again.json()["spooled"]) == (0, True, 1)
    other = _parts(_png(rgb[:, :, ::-1]), _png(depth_mm), depth_scale="1000", timestamp="9.0")
    r = writer.post(f"/maps/{map_id}/frames", headers={"Idempotency-Key": "cam0-000001"}, **other)
    assert r.status_code == 409 and "other content" in r.json()["detail"]
    r = writer.post(f"/maps/{map_id}/frames", headers={"Idempotency-Key": "a b"}, **parts)
    assert r.status_code == 422 and "Idempotency-Key" in r.json()["detail"]
    assert [f.frame_idx for f in SpoolSource(tmp_path / "spool", map_id)] == [0]
    # A dead-lettered frame is listed by the admin spool endpoint and counted in /metrics.
    SpoolSource(tmp_path / "spool", map_id).dead_letter(0, "ValueError: poison")
    body = writer.get("/admin/spool", headers=auth["admin"]).json()
    assert body["pending"] == {map_id: 0}
    assert [(e["map_id"], e["frame_idx"], e["reason"]) for e in body["dead_letter"]] == [
        (map_id, 0, "ValueError: poison")
    ]
    assert f'ssg_dead_letter_frames{{map_id="{map_id}"}} 1.0' in writer.get("/metrics").text
