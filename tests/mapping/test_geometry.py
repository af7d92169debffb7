"""The mapper's fast geometry paths against their plain definitions: same values, to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from service.mapping import geometry as geo
from service.mapping import synthetic as syn
from service.mapping.config import MappingConfig
from service.mapping.mapper import Mapper, _fit
from service.records import MapSpec


def _keys(rng: np.random.Generator, n: int, side: int, lo: int = 0) -> np.ndarray:
    return geo.pack(rng.integers(lo, lo + side, (n, 3)))


def test_pack_unpack_round_trip_and_sorted_unique() -> None:
    rng = np.random.default_rng(0)
    cells = rng.integers(-(1 << 20), 1 << 20, (500, 3))
    keys = geo.pack(cells)
    assert np.all(keys[1:] > keys[:-1])
    assert np.array_equal(geo.unpack(keys), np.unique(cells, axis=0).astype(np.int32))
    raw = geo.pack_raw(cells)
    assert np.array_equal(geo.unique_sorted(raw), np.unique(raw))
    assert np.array_equal(geo.unique_sorted(np.sort(raw)), np.unique(raw))
    assert geo.unpack(geo.pack(np.zeros((0, 3), np.int32))).shape == (0, 3)


def test_union_and_added_keys_match_numpy_set_operations() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        a = _keys(rng, int(rng.integers(0, 400)), int(rng.integers(1, 12)))
        b = _keys(rng, int(rng.integers(0, 400)), int(rng.integers(1, 12)), lo=int(rng.integers(0, 4)))
        assert np.array_equal(geo.union(a, b), np.union1d(a, b))
        merged, added = geo.union_added(a, b)
        assert np.array_equal(merged, np.union1d(a, b))
        assert np.array_equal(added, np.setdiff1d(b, a))


def _descriptor_reference(points: np.ndarray) -> np.ndarray:
    # The descriptor as first written (numpy's mean and std, one cloud at a time), with yaw 0 for a footprint
    # whose covariance is isotropic (no principal axis).
    p = np.asarray(points, dtype=np.float64)
    xy = p[:, :2] - p[:, :2].mean(axis=0)
    cxx, cyy, cxy = float(xy[:, 0] @ xy[:, 0]), float(xy[:, 1] @ xy[:, 1]), float(xy[:, 0] @ xy[:, 1])
    isotropic = np.hypot(cxx - cyy, 2.0 * cxy) <= 1e-9 * (cxx + cyy)
    theta = 0.0 if isotropic else 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    major = np.array([np.cos(theta), np.sin(theta)])
    if major[0] < 0 or (major[0] == 0 and major[1] < 0):
        major = -major
    minor = np.array([-major[1], major[0]])
    u, w, z = p[:, :2] @ major, p[:, :2] @ minor, p[:, 2]
    lo = np.array([u.min(), w.min(), z.min()])
    hi = np.array([u.max(), w.max(), z.max()])
    mid = (lo + hi) / 2.0
    centre = np.array([mid[0] * major[0] + mid[1] * minor[0], mid[0] * major[1] + mid[1] * minor[1], mid[2]])
    std = np.stack([u - mid[0], w - mid[1], z - mid[2]], axis=1).std(axis=0)
    ln, wd, h = (float(x) for x in hi - lo)
    return np.array([*centre, *std, ln, wd, h, max(ln, wd, h), ln * wd * h], dtype=np.float32)


def _clouds(n_clouds: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_clouds):
        n = int(rng.integers(1, 600))
        if k % 2:  # voxel centres
            out.append((rng.integers(-500, 500, (n, 3)) + 0.5) * 0.02)
        else:
            out.append(rng.standard_normal((n, 3)) * rng.uniform(0.01, 5.0) + rng.uniform(-20, 20, 3))
    return out


def test_descriptor_equals_numpy_mean_and_std() -> None:
    # Summation orders differ (per-cloud reductions against BLAS dot products): equal up to round-off, which
    # is below float32's resolution for all but degenerate spreads (two points: a minor std of ~1e-16).
    for p in _clouds(500, 2):
        got, ref = geo.descriptor(p), _descriptor_reference(p)
        scale = float(np.abs(p).max()) + 1.0
        assert np.allclose(got, ref, rtol=1e-6, atol=1e-12 * scale**3), (got, ref)


def test_descriptors_of_many_clouds_equal_each_cloud_alone_to_the_bit() -> None:
    clouds = _clouds(300, 7)
    starts = np.cumsum([0] + [c.shape[0] for c in clouds[:-1]])
    batch = geo.descriptors(np.concatenate(clouds), starts)
    assert batch.shape == (300, 11) and batch.dtype == np.float32
    for row, c in zip(batch, clouds, strict=True):
        assert row.tobytes() == geo.descriptor(c).tobytes()
    with pytest.raises(ValueError, match="every cloud needs a point"):
        geo.descriptors(np.zeros((4, 3)), np.array([0, 2, 2]))


def test_a_square_footprint_has_no_yaw_in_any_point_order() -> None:
    # A 7 x 7 x 3 block of voxel centres: isotropic in x-y, so the box is the axis-aligned one, whatever the
    # order of the points (which changes the round-off of the covariance, and with it any angle).
    g = np.stack(np.meshgrid(np.arange(7), np.arange(7), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    p = (g + 0.5) * 0.02 + np.array([1.0, -2.0, 0.3])
    rng = np.random.default_rng(8)
    for _ in range(20):
        d = geo.descriptor(p[rng.permutation(p.shape[0])])
        assert np.array_equal(d[6:9], np.float32([0.12, 0.12, 0.04]))
        assert np.allclose(d[:3], [1.07, -1.93, 0.33], atol=1e-6)


_NEIGHBOURS = np.array(
    [(dx << 42) + (dy << 21) + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
    dtype=np.int64,
)


def test_voxel_fit_equals_the_27_neighbour_lookup() -> None:
    rng = np.random.default_rng(3)
    for _ in range(500):
        keys = _keys(rng, int(rng.integers(0, 300)), 10)
        sample = _keys(rng, int(rng.integers(0, 200)), 14, lo=-2)
        if sample.size == 0 or keys.size == 0:
            expected = 0.0
        else:
            cand = (sample[:, None] + _NEIGHBOURS[None, :]).ravel()
            pos = np.minimum(np.searchsorted(keys, cand), keys.size - 1)
            expected = float((keys[pos] == cand).reshape(sample.size, -1).any(axis=1).mean())
        assert _fit(sample, keys) == expected


def test_incremental_geometry_equals_a_full_recompute() -> None:
    scene = syn.SyntheticScene(dense_dim=16, semantic_dim=8, voxel_size=0.05, seed=5, row=6)
    spec = MapSpec(map_id="g", encoder="test", semantic_dim=8, dense_dim=16, voxel_size=0.05)
    mapper = Mapper(spec, MappingConfig(max_voxels=300))
    scene.add_objects(12)
    rng = np.random.default_rng(5)
    for frame in range(12):
        mapper.integrate(scene.observe(frame, scene.neighbourhood(6, rng), split_prob=0.3, rng=rng))
    objs = list(mapper._objs.values())
    before = [(o.bmin, o.bmax, o.centroid, o.descriptor, o.blocks, o.level) for o in objs]
    for o in objs:
        o.pending = None  # forget what the refreshes accumulated: everything from the voxel set alone
    mapper._refresh_many(objs)
    for o, (bmin, bmax, centroid, desc, blocks, level) in zip(objs, before, strict=True):
        assert np.array_equal(o.bmin, bmin) and np.array_equal(o.bmax, bmax)
        assert np.array_equal(o.centroid, centroid) and np.array_equal(o.descriptor, desc)
        assert np.array_equal(o.blocks, blocks) and o.level == level


def test_pairwise_box_iou_equals_the_one_against_many_iou() -> None:
    rng = np.random.default_rng(6)
    for _ in range(200):
        k = int(rng.integers(1, 20))
        bmin = rng.uniform(-2, 2, 3).astype(np.float32)
        bmax = (bmin + rng.uniform(-0.1, 1.5, 3)).astype(np.float32)
        omin = rng.uniform(-2, 2, (k, 3)).astype(np.float32)
        omax = (omin + rng.uniform(-0.1, 1.5, (k, 3))).astype(np.float32)
        one = geo.box_iou(bmin, bmax, omin, omax)
        pairs = geo.box_iou_pairs(np.tile(bmin, (k, 1)), np.tile(bmax, (k, 1)), omin, omax)
        assert one.dtype == pairs.dtype and np.array_equal(one, pairs)


def test_voxel_hash_neighbours_follow_inserts_updates_and_removals() -> None:
    from service.mapping.index import VoxelHash

    rng = np.random.default_rng(9)
    h, truth = VoxelHash(), {}
    for _ in range(400):
        seq = int(rng.integers(0, 12))
        if rng.random() < 0.15:
            h.remove(seq)
            truth.pop(seq, None)
        else:
            blocks = np.unique(rng.integers(0, 40, int(rng.integers(0, 8)))).astype(np.int64)
            h.insert(seq, blocks)
            truth[seq] = set(blocks.tolist())
        for s in range(12):
            want = {t for t, b in truth.items() if t != s and b & truth.get(s, set())}
            assert h.neighbours(s) == want
