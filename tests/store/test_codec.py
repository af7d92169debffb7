"""The compact array encodings and the delta content hash (no database)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service.errors import InvalidInput
from service.records import MapSpec
from service.store import codec
from service.store.synthetic import SyntheticMap


def test_voxels_round_trip_as_little_endian_int32_triples() -> None:
    v = np.array([[1, -2, 3], [2**31 - 1, -(2**31), 0]], dtype=np.int64)
    b = codec.voxels_to_bytes(v)
    assert len(b) == 24 and b[:4] == (1).to_bytes(4, "little", signed=True)
    out = codec.voxels_from_bytes(b)
    assert out.dtype == np.int32 and out.flags.writeable
    np.testing.assert_array_equal(out, v)
    assert codec.voxels_from_bytes(b"").shape == (0, 3)


def test_float_encodings() -> None:
    x = np.random.default_rng(0).standard_normal(37).astype(np.float32)
    assert codec.f32_from_bytes(codec.f32_to_bytes(x)).tobytes() == x.tobytes()
    h = codec.f16_from_bytes(codec.f16_to_bytes(x))
    assert h.dtype == np.float32 and len(codec.f16_to_bytes(x)) == 74
    np.testing.assert_allclose(h, x, rtol=1e-3, atol=1e-3)
    assert np.asarray(codec.floats(x), dtype=np.float32).tobytes() == x.tobytes()


def test_delta_hash_is_stable_and_content_sensitive() -> None:
    spec = MapSpec("m", "e", 8, 4, 0.05)
    d0 = SyntheticMap(spec, seed=1, segments_per_frame=3, new_per_frame=2, voxels_per_object=10).next_delta()
    again = SyntheticMap(
        spec, seed=1, segments_per_frame=3, new_per_frame=2, voxels_per_object=10
    ).next_delta()
    assert codec.delta_hash(d0) == codec.delta_hash(again)
    assert codec.delta_hash(replace(d0, timings_ms=(("x", 1.0),))) == codec.delta_hash(d0)
    o = d0.objects[0]
    moved = replace(o, centroid=o.centroid + np.float32(1e-6))
    assert codec.delta_hash(replace(d0, objects=(moved, *d0.objects[1:]))) != codec.delta_hash(d0)
    assert codec.delta_hash(replace(d0, created=d0.created[:1])) != codec.delta_hash(d0)


def test_rows_keep_their_content_but_not_their_repr() -> None:
    rows = codec.Rows([{"a": b"x" * 10_000}])
    assert rows == [{"a": b"x" * 10_000}]
    assert repr(rows) == "<1 rows>"


def test_large_voxel_arrays_are_compressed_losslessly_and_tell_their_layout() -> None:
    rng = np.random.default_rng(3)
    surface = np.cumsum(rng.integers(-1, 2, (2000, 3)), axis=0).astype(np.int32) + 400
    extremes = rng.integers(-(2**31), 2**31, (500, 3)).astype(np.int32)  # deltas wrap around int32
    for v in (surface, extremes, surface[: codec.VOXEL_COMPRESS_MIN]):
        b = codec.voxels_to_bytes(v)
        assert b[:1] == b"Z" and len(b) % 12 != 0
        out = codec.voxels_from_bytes(b)
        assert out.dtype == np.int32 and out.flags.writeable
        np.testing.assert_array_equal(out, v)
    assert len(codec.voxels_to_bytes(surface)) < 12 * len(surface) / 4
    small = surface[: codec.VOXEL_COMPRESS_MIN - 1]
    assert len(codec.voxels_to_bytes(small)) == 12 * len(small)
    # Blobs of the plain layout (written before compression) still decode.
    np.testing.assert_array_equal(codec.voxels_from_bytes(surface.astype("<i4").tobytes()), surface)
    with pytest.raises(InvalidInput, match="neither"):
        codec.voxels_from_bytes(b"Q" + bytes(12))
