"""The compact array encodings and the delta content hash (no database)."""

from __future__ import annotations

import hashlib
import re
import struct
import zlib
from dataclasses import replace

import numpy as np
import pytest

from service.bench.synthetic_map import SyntheticMap
from service.errors import InvalidInput
from service.records import FrameDelta, FrameInfo, MapSpec, Merge, ObjectState, Predicate, SegmentRecord
from service.store import codec


def test_small_voxel_arrays_round_trip_raw() -> None:
    v = np.array([[1, -2, 3], [2**31 - 1, -(2**31), 0]], dtype=np.int64)
    b = codec.voxels_to_bytes(v)
    assert b[:1] == b"\0" and len(b) == 25  # a small array: raw little-endian int32 triples
    assert b[1:5] == (1).to_bytes(4, "little", signed=True)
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
    # Why an object was retired is content: two reasons, two hashes.
    gone = replace(o, retired_frame=0, retired_reason="pruned")
    pruned = codec.delta_hash(replace(d0, objects=(gone, *d0.objects[1:])))
    spurious = codec.delta_hash(
        replace(d0, objects=(replace(gone, retired_reason="spurious"), *d0.objects[1:]))
    )
    assert len({pruned, spurious, codec.delta_hash(d0)}) == 3
    # So are the observation runs (cannot_link), when the map keeps them; none hashes as before.
    runs = {
        codec.delta_hash(replace(d0, objects=(replace(o, observed=r), *d0.objects[1:])))
        for r in (((0, 3),), ((0, 2),), ((0, 0), (2, 3)), ())
    }
    assert len(runs) == 4 and codec.delta_hash(d0) not in runs


def test_rows_keep_their_content_but_not_their_repr() -> None:
    rows = codec.Rows([{"a": b"x" * 10_000}])
    assert rows == [{"a": b"x" * 10_000}]
    assert repr(rows) == "<1 rows>"


def test_voxel_arrays_are_compressed_losslessly_and_tell_their_delta_width() -> None:
    rng = np.random.default_rng(3)
    surface = np.cumsum(rng.integers(-1, 2, (2000, 3)), axis=0).astype(np.int32) + 400
    extremes = rng.integers(-(2**31), 2**31, (500, 3)).astype(np.int32)  # deltas wrap around int32
    for v, tag in ((surface, b"\2"), (extremes, b"\4"), (surface[:64], b"\2"), (surface[:63], b"\0")):
        b = codec.voxels_to_bytes(v)
        assert b[:1] == tag
        out = codec.voxels_from_bytes(b)
        assert out.dtype == np.int32 and out.flags.writeable
        np.testing.assert_array_equal(out, v)
    assert len(codec.voxels_to_bytes(surface)) < 12 * len(surface) / 4
    with pytest.raises(InvalidInput, match="neither the raw form"):
        codec.voxels_from_bytes(b"Q" + bytes(12))
    with pytest.raises(InvalidInput, match="neither the raw form"):
        codec.voxels_from_bytes(b"\0" + bytes(13))
    with pytest.raises(InvalidInput, match="zlib"):
        codec.voxels_from_bytes(b"\2" + bytes(12))


def _cells_with_step(step: int) -> np.ndarray:
    """64 cells whose row deltas are 0 or 1 except one of ``step`` (row 40 minus row 39, z column)."""
    d = np.zeros((64, 3), dtype=np.int64)
    d[0] = (5, -7, 9)
    d[1:, 0] = np.arange(1, 64) % 2
    d[40, 2] = step
    return np.cumsum(d, axis=0)


@pytest.mark.parametrize(
    ("step", "tag"), [(2**15 - 1, b"\2"), (-(2**15), b"\2"), (2**15, b"\4"), (-(2**15) - 1, b"\4")]
)
def test_int16_deltas_until_one_does_not_fit(step: int, tag: bytes) -> None:
    v = _cells_with_step(step)
    assert np.diff(v, axis=0)[39, 2] == step
    b = codec.voxels_to_bytes(v)
    assert b[:1] == tag
    out = codec.voxels_from_bytes(b)
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, v)


def test_int16_layout_keeps_int32_first_row_and_wrapped_deltas() -> None:
    # The first row is stored as int32 whatever its size; a step from 2**31 - 1 to -2**31 wraps to +1 (fits).
    v = np.zeros((100, 3), dtype=np.int64)
    v[:, 0] = 2**31 - 1 - 50 + np.arange(100)
    v[:, 0] = (v[:, 0] + 2**31) % 2**32 - 2**31
    v[:, 1] = -(2**31)
    v[:, 2] = 123_456_789
    b = codec.voxels_to_bytes(v)
    assert b[:1] == b"\2"
    np.testing.assert_array_equal(codec.voxels_from_bytes(b), v)
    raw = zlib.decompress(b[1:])
    assert len(raw) == 12 + 6 * 99
    np.testing.assert_array_equal(np.frombuffer(raw[:12], "<i4"), v[0])
    # Byte planes: x low bytes (all 1), x high bytes (0), then the zero planes of y and z.
    assert raw[12 : 12 + 99] == b"\1" * 99 and raw[12 + 99 :] == bytes(5 * 99)


def test_every_length_round_trips() -> None:
    rng = np.random.default_rng(11)
    for m in range(1, 400):
        v = np.cumsum(rng.integers(-300, 300, (m, 3)), axis=0)
        b = codec.voxels_to_bytes(v)
        assert b[:1] == (b"\2" if m >= codec.VOXEL_COMPRESS_MIN else b"\0")
        np.testing.assert_array_equal(codec.voxels_from_bytes(b), v)


def test_corrupt_int16_blob_is_invalid_input() -> None:
    bad = b"\2" + zlib.compress(bytes(12 + 5), 1)
    with pytest.raises(InvalidInput, match="not 12 \\+ 6"):
        codec.voxels_from_bytes(bad)


def test_delta_hash_is_sha256_with_a_prefix() -> None:
    spec = MapSpec("m", "e", 8, 4, 0.05)
    gen = SyntheticMap(spec, seed=2, segments_per_frame=3, new_per_frame=2, voxels_per_object=100)
    d0, d1 = gen.next_delta(), gen.next_delta()
    h0 = codec.delta_hash(d0)
    assert re.fullmatch(r"sha256:[0-9a-f]{64}", h0)
    assert codec.delta_hash(d1) != h0


class _ReferenceHasher:
    """The canonical form as first written: one ``update`` per piece (kept here as the reference)."""

    def __init__(self, h: object) -> None:
        self._h = h

    def text(self, s: str) -> None:
        b = s.encode("utf-8")
        self._h.update(struct.pack("<Q", len(b)))  # type: ignore[attr-defined]
        self._h.update(b)  # type: ignore[attr-defined]

    def num(self, x: float | int | None) -> None:
        self.text("None" if x is None else (str(x) if isinstance(x, int) else float(x).hex()))

    def array(self, a: np.ndarray, dtype: str) -> None:
        arr = np.ascontiguousarray(np.asarray(a), dtype=dtype)
        self.text(f"{dtype}{arr.shape}")
        self._h.update(arr.tobytes())  # type: ignore[attr-defined]


def _reference_digest(delta: FrameDelta, hasher: object) -> str:
    h = _ReferenceHasher(hasher)
    fr = delta.frame
    h.text("frame")
    for fv in (fr.frame_idx, fr.timestamp, fr.width, fr.height):
        h.num(fv)
    h.array(fr.T_world_cam, "<f8")
    h.array(fr.K, "<f8")
    h.text("segments")
    for s in delta.segments:
        h.text(s.id)
        h.text(s.object_id)
        for a in (s.centroid, s.bbox_min, s.bbox_max, s.descriptor):
            h.array(a, "<f4")
        h.num(s.n_points)
        h.num(s.view_score)
        h.text(repr(tuple(int(v) for v in s.pixel_box)))
        h.array(s.dense, "<f2")
        h.array(s.semantic, "<f2")
        h.array(np.asarray(s.voxels).reshape(-1, 3), "<i4")
    h.text("created")
    for c in delta.created:
        h.text(c)
    h.text("objects")
    for o in delta.objects:
        h.text(o.id)
        for v in (o.first_frame, o.last_frame, o.n_obs, o.weight, o.retired_frame):
            h.num(v)
        if o.retired_reason is not None:
            h.text(o.retired_reason)
        if o.observed is not None:
            h.text(",".join(str(int(v)) for run in o.observed for v in run))
        for a in (o.centroid, o.bbox_min, o.bbox_max, o.descriptor, o.dense, o.semantic):
            h.array(a, "<f4")
        h.array(np.asarray(o.voxels).reshape(-1, 3), "<i4")
    h.text("merges")
    for m in delta.merges:
        h.text(m.absorbed)
        h.text(m.into)
    h.text("predicates")
    for p in delta.predicates:
        h.text(p.subject)
        h.text(p.predicate)
        h.text(p.object)
        h.num(p.score)
        h.text(p.source)
    h.text("predicates_removed")
    for t in delta.predicates_removed:
        for part in t:
            h.text(part)
    return hasher.hexdigest()  # type: ignore[attr-defined]


def _odd_delta() -> FrameDelta:
    """A small hand-made delta whose fields take the unusual forms the canonical form must still treat alike:
    lists and tuples for arrays, float64 and strided views, numpy scalars, a 0-d array, voxel arrays on either side
    of the size at which the hash is fed them separately, empty arrays, non-ASCII ids."""
    cells = np.arange(3 * 700, dtype=np.int64).reshape(700, 3) * 7 - 1000
    T = np.eye(4)
    T[:3, 3] = (0.25, -1.0 / 3.0, 1.5)
    fr = FrameInfo(
        frame_idx=7, timestamp=np.float32(0.2), T_world_cam=T.T, K=np.eye(3).tolist(), width=640, height=True
    )
    seg = SegmentRecord(
        id="m:F7:S0",
        object_id="m:O1",
        centroid=[0.1, 0.2, 0.3],
        bbox_min=np.zeros(3),
        bbox_max=np.arange(6, dtype=np.float32)[::2],
        descriptor=np.linspace(0, 1, 11),
        n_points=np.int64(42),
        view_score=0.5,
        pixel_box=(np.int32(1), 2, 3.0, 4),
        dense=np.full(8, 1 / 3, dtype=np.float64),
        semantic=np.float32(2.5),
        voxels=cells[:100],
    )
    obj = ObjectState(
        id="m:O1é",
        first_frame=3,
        last_frame=np.int64(7),
        n_obs=2,
        weight=1.25,
        centroid=np.array([1.0, 2.0, 3.0], dtype=np.float32),
        bbox_min=(0, 0, 0),
        bbox_max=np.ones((1, 3), dtype=np.float16),
        descriptor=np.zeros(11, dtype=np.float32),
        dense=np.zeros(0, dtype=np.float32),
        semantic=np.ones(600, dtype=np.float32),  # 2,400 bytes: fed on its own
        voxels=cells[::-1],
        retired_frame=None,
    )
    small = replace(obj, id="m:O2", voxels=cells[:2].tolist(), semantic=np.ones(500), retired_frame=7)
    return FrameDelta(
        frame=fr,
        segments=(seg, replace(seg, id="m:F7:S1", voxels=np.zeros((0, 3), dtype=np.int32))),
        created=("m:O2",),
        objects=(obj, small),
        merges=(Merge("m:O2", "m:O1"),),
        predicates=(Predicate("m:O1", "CLOSE_BY", "m:O2", np.float32(0.75)),),
        predicates_removed=(("m:O1", "INSIDE", "m:O2"),),
    )


def test_delta_hash_feeds_the_same_bytes_as_one_update_per_piece() -> None:
    spec = MapSpec("m", "e", 8, 4, 0.05)
    gen = SyntheticMap(spec, seed=4, segments_per_frame=5, new_per_frame=2, voxels_per_object=300)
    odd = _odd_delta()
    with_reason = replace(odd, objects=(odd.objects[0], replace(odd.objects[1], retired_reason="merged")))
    with_runs = replace(odd, objects=(replace(odd.objects[0], observed=((3, 5), (7, 7))), odd.objects[1]))
    deltas = [gen.next_delta(), gen.next_delta(merge=True), gen.next_delta(), odd, with_reason, with_runs]
    for d in deltas:
        assert codec.delta_hash(d) == "sha256:" + _reference_digest(d, hashlib.sha256())


def test_delta_hash_of_a_fixed_delta_is_pinned() -> None:
    # Values computed with the one-update-per-piece implementation: frames committed with it hold these.
    d = _odd_delta()
    assert codec.delta_hash(d) == "sha256:" + _PINNED_SHA256


def test_floats_are_the_float32_values_as_python_floats() -> None:
    rng = np.random.default_rng(9)
    for n in (0, 1, 3, 11, 64, 65, 384):
        x = rng.standard_normal(n)
        out = codec.floats(x)
        assert all(type(v) is float for v in out)
        assert out == x.astype(np.float32).astype(np.float64).tolist()
    assert codec.floats(np.float32(1.5)) == [1.5]


_PINNED_SHA256 = "6b80fa209180212951cf110f886eb2ab2a852308bf54eb0819c52a7234410ae5"


def test_packed_state_round_trips_every_kind_bit_exact() -> None:
    rng = np.random.default_rng(3)
    f32 = rng.standard_normal(384).astype(np.float32)
    fields = [
        ("n", 7),
        ("big", -(2**62)),
        ("w", 0.1 + 1e-17),
        ("none", None),
        ("why", "merged ü"),
        ("vec", f32),
        ("box", rng.standard_normal((2, 3)).astype(np.float64)),
        ("cells", np.array([[1, -2, 3]], dtype=np.int32)),
        ("runs", ((1, 4), (9, 9))),
        ("frames", (3, 5)),
        ("empty", ()),
    ]
    b = codec.state_to_bytes(fields)
    assert b.startswith(codec.STATE_MAGIC)
    out = codec.state_from_bytes(b)
    assert list(out) == [k for k, _ in fields]
    assert (out["n"], out["big"], out["w"], out["none"], out["why"]) == (
        7,
        -(2**62),
        0.1 + 1e-17,
        None,
        "merged ü",
    )
    assert out["runs"] == ((1, 4), (9, 9)) and out["frames"] == (3, 5) and out["empty"] == ()
    for k in ("vec", "box", "cells"):
        want = dict(fields)[k]
        assert out[k].dtype == want.dtype and out[k].shape == want.shape and out[k].flags.writeable
        assert out[k].tobytes() == want.tobytes()
    assert len(b) == 5 + 112 + 1677  # magic and head length, the head, the values (1,536 bytes the vector)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (True, "bool"),
        ({"a": 1}, "dict"),
        (np.array(["x"]), "arrays of"),
        ((1.5, 2.0), "tuple must hold ints"),
    ],
)
def test_packed_state_refuses_values_it_would_not_read_back(value: object, message: str) -> None:
    with pytest.raises(InvalidInput, match=message):
        codec.state_to_bytes([("f", value)])


def test_packed_state_refuses_malformed_bytes() -> None:
    good = codec.state_to_bytes([("v", np.ones(4, np.float32))])
    cut_head, odd_kind = good[:3] + b"\x09\x00\x01v\x04", b"OS1\x03\x00\x01v\x09"
    for bad in (b"XX1", good[:-3], good + b"\0", cut_head, odd_kind):
        with pytest.raises(InvalidInput, match="state bytes"):
            codec.state_from_bytes(bad)
