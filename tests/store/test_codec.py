"""The compact array encodings and the delta content hash (no database)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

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
