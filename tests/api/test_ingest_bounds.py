"""Ingest refuses with 422, before any decoding or allocation, what the file readers refuse and what would crash."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from service.errors import InvalidInput
from service.sources.base import FOCAL_RANGE_PX, MAX_TRANSLATION_M, check_intrinsics, check_pose
from tests.api.test_ingest import K, _npy, _parts, _png, _pose


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height (one empty IDAT): decoding it would allocate the whole image."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    )


def _npy_claiming(shape: tuple[int, int]) -> bytes:
    header = repr({"descr": "<f4", "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\x00" * 64


@pytest.fixture
def writer(client, auth):
    client.headers.update(auth["write"])
    return client


@pytest.fixture
def good() -> tuple[bytes, bytes]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(0, 4000, (24, 32), dtype=np.uint16)
    return _png(rgb), _png(depth)


def _far_pose() -> list[list[float]]:
    T = _pose()
    T[0][3] = 1e300
    return T


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"pose": json.dumps(_far_pose())}, "translation"),
        ({"intrinsics": json.dumps([[1e-300, 0, 16], [0, 1e-300, 12], [0, 0, 1]])}, "plausible"),
        ({"intrinsics": json.dumps([[1e9, 0, 16], [0, 1e9, 12], [0, 0, 1]])}, "plausible"),
        ({"pose": "[" * 100_000}, "characters long"),
        ({"pose": "[" * 1500 + "]" * 1500}, "not a JSON array"),
        ({"intrinsics": "[" * 3000}, "not a JSON array"),
    ],
)
def test_ingest_refuses_what_would_crash_the_worker(writer, map_id, good, change, needle) -> None:
    parts = _parts(good[0], good[1], depth_scale="1000")
    parts["data"].update(change)
    r = writer.post(f"/maps/{map_id}/frames", **parts)
    assert r.status_code == 422, r.text
    assert needle in r.json()["detail"]


def test_deep_json_is_refused_not_a_recursion_error() -> None:
    from service.api.ingest import parse_matrix

    with pytest.raises(InvalidInput, match="not a JSON array"):
        parse_matrix("[" * 1500 + "]" * 1500, (4, 4), "pose")


def test_huge_image_headers_are_refused_before_decoding(writer, map_id, good) -> None:
    for (w, h), needle in (
        ((16000, 16000), "header claims more than"),
        ((9000, 100), "is 9000x100; expected sides between 8 and 8192"),
    ):
        huge = _png_header_only(w, h)
        r = writer.post(f"/maps/{map_id}/frames", **_parts(huge, good[1], depth_scale="1000"))
        assert r.status_code == 422 and needle in r.json()["detail"], r.text
        r = writer.post(f"/maps/{map_id}/frames", **_parts(good[0], huge, depth_scale="1000"))
        assert r.status_code == 422 and needle in r.json()["detail"], r.text


@pytest.mark.parametrize(
    ("shape", "needle"), [((100000, 100000), "header claims shape"), ((16, 16), "follow it")]
)
def test_npy_header_is_checked_before_loading(writer, map_id, good, shape, needle) -> None:
    r = writer.post(f"/maps/{map_id}/frames", **_parts(good[0], _npy_claiming(shape), "d.npy"))
    assert r.status_code == 422, r.text
    assert needle in r.json()["detail"]


def test_npy_of_the_right_size_still_loads(writer, map_id, good) -> None:
    depth = np.full((24, 32), 1.5, dtype=np.float32)
    r = writer.post(f"/maps/{map_id}/frames", **_parts(good[0], _npy(depth), "d.npy"))
    assert r.status_code == 202, r.text


def test_text_query_as_of_beyond_64_bits_is_422(client, seeded) -> None:
    for as_of in (2**63, 2**64 + 5):
        r = client.post(f"/maps/{seeded.map_id}/query/text", json={"text": "mug", "as_of": as_of})
        assert r.status_code == 422, r.text
        assert "as_of" in r.json()["detail"]


def test_readers_and_ingest_share_the_plausible_ranges() -> None:
    T = np.asarray(_pose())
    check_pose(T, "t")
    T[2, 3] = MAX_TRANSLATION_M * 2
    with pytest.raises(InvalidInput, match="translation"):
        check_pose(T, "t")
    Kf = np.asarray(K)
    check_intrinsics(Kf, "k")
    Kf[0, 0] = Kf[1, 1] = FOCAL_RANGE_PX[0] / 2
    with pytest.raises(InvalidInput, match="plausible"):
        check_intrinsics(Kf, "k")


def test_the_key_is_checked_before_the_body_is_read(client, map_id, auth) -> None:
    read_chunks = 0

    def body():
        nonlocal read_chunks
        yield b'--xx\r\nContent-Disposition: form-data; name="rgb"; filename="a.png"\r\n\r\n'
        for _ in range(1000):
            read_chunks += 1
            yield b"x" * 60_000
        yield b"\r\n--xx--\r\n"

    ctype = {"content-type": "multipart/form-data; boundary=xx"}
    cases = [
        ({}, 401, "needs an API key with role 'write'"),
        ({"Authorization": "Bearer not-a-key"}, 401, "not valid"),
        (auth["read"], 403, "needs role 'write'"),
    ]
    for headers, status, needle in cases:
        read_chunks = 0
        r = client.post(f"/maps/{map_id}/frames", content=body(), headers={**ctype, **headers})
        assert r.status_code == status, r.text
        assert needle in r.json()["detail"]
        assert read_chunks < 1000  # the 60 MB body was not read whole
    r = client.post("/cypher", json={"query": "RETURN 1 AS x"}, headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401
    assert (
        client.post("/cypher", json={"query": "RETURN 1 AS x"}).status_code == 200
    )  # open reads on loopback
