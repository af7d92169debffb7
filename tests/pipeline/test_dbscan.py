"""DBSCAN in torch against scikit-learn's, on random and adversarial point sets, single and batched."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import DBSCAN

from service.errors import InvalidInput
from service.pipeline.dbscan import (
    cell_dbscan,
    dbscan,
    keep_largest_clusters,
    lattice_dbscan,
    lattice_offsets,
    radius_pairs,
    radius_pairs_kdtree,
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _sk(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    return DBSCAN(eps=eps, min_samples=min_points).fit(points).labels_


def _ours(points: np.ndarray, eps: float, min_points: int, device: str = "cpu", **kw) -> np.ndarray:
    return dbscan(torch.from_numpy(points).to(device), eps, min_points, **kw).cpu().numpy()


@pytest.mark.parametrize("neighbours", ["grid", "kdtree"])
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", range(8))
def test_random_sets_equal_sklearn_labels_exactly(seed: int, device: str, neighbours: str) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 600))
    # Blobs plus uniform noise, so that core, border and noise points all occur.
    centres = rng.uniform(0, 2, (int(rng.integers(1, 5)), 3))
    blob = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 0.08, (n, 3))
    noise = rng.uniform(-0.5, 2.5, (n // 4, 3))
    points = np.concatenate([blob, noise])
    eps = float(rng.uniform(0.04, 0.25))
    min_points = int(rng.integers(1, 10))
    got = _ours(points, eps, min_points, device, neighbours=neighbours)
    np.testing.assert_array_equal(got, _sk(points, eps, min_points))


def test_float32_large_set_and_small_chunks_agree() -> None:
    rng = np.random.default_rng(7)
    points = (rng.normal(size=(8000, 3)) * 0.2).astype(np.float32)
    ref = _sk(points.astype(np.float64), 0.05, 10)
    got = _ours(points, 0.05, 10)
    assert (got == ref).mean() > 0.999  # float32 vs float64 distances may flip pairs right at eps
    np.testing.assert_array_equal(_ours(points, 0.05, 10, chunk_pairs=5000, neighbours="grid"), got)


def test_empty_and_single_point() -> None:
    assert _ours(np.zeros((0, 3)), 0.1, 3).shape == (0,)
    np.testing.assert_array_equal(_ours(np.zeros((1, 3)), 0.1, 1), [0])
    np.testing.assert_array_equal(_ours(np.zeros((1, 3)), 0.1, 2), [-1])


def test_all_identical_points() -> None:
    points = np.full((50, 3), 1.25)
    np.testing.assert_array_equal(_ours(points, 0.01, 5), np.zeros(50))
    np.testing.assert_array_equal(_ours(points, 0.01, 51), np.full(50, -1))


def test_two_clusters_exactly_eps_apart_join_as_sklearn() -> None:
    # Points on a line with spacing 0.25 and a gap of exactly eps=0.5: distance <= eps joins them.
    a = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]])
    b = a + np.array([1.0, 0, 0])
    points = np.concatenate([a, b])
    for eps, mp in ((0.5, 2), (0.5, 3), (0.25, 2), (0.25, 3), (0.4999, 2)):
        for nb in ("grid", "kdtree"):
            np.testing.assert_array_equal(_ours(points, eps, mp, neighbours=nb), _sk(points, eps, mp))
    assert len(set(_ours(points, 0.5, 2))) == 1
    assert len(set(_ours(points, 0.4999, 2))) == 2


def test_noise_only() -> None:
    points = np.arange(30, dtype=np.float64)[:, None] * np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(_ours(points, 0.5, 2), np.full(30, -1))


def test_border_point_goes_to_cluster_with_smallest_first_core_point() -> None:
    # Dyadic coordinates so that distances are exact; the last point is a border point of both clusters.
    a = np.array([0.0, 0.0625, 0.125, 0.1875, 0.25])
    b = a + 1.0
    for first, second in ((a, b), (b, a)):
        x = np.concatenate([first, second, [0.625]])
        points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
        got = _ours(points, 0.375, 4)
        np.testing.assert_array_equal(got, _sk(points, 0.375, 4))
        assert got[-1] == 0  # the cluster whose first core point comes first


def test_batch_equals_per_segment_runs_and_never_crosses_segments() -> None:
    rng = np.random.default_rng(3)
    parts, seg = [], []
    for s in range(5):
        n = int(rng.integers(0, 300))
        parts.append(rng.normal(0, 0.1, (n, 3)))  # all segments overlap in space on purpose
        seg.append(np.full(n, s))
    points = np.concatenate(parts)
    seg_ids = np.concatenate(seg)
    got = _ours(points, 0.05, 4, segment_ids=torch.from_numpy(seg_ids))
    for s, part in enumerate(parts):
        ref = _sk(part, 0.05, 4)
        mine = got[seg_ids == s]
        assert (mine >= 0).sum() == (ref >= 0).sum()
        # Same partition: relabel by first appearance.
        assert _canon(mine) == _canon(ref)
    clusters = {int(lbl): set(seg_ids[got == lbl]) for lbl in set(got.tolist()) if lbl >= 0}
    assert all(len(v) == 1 for v in clusters.values())


def _canon(labels: np.ndarray) -> list[int]:
    mapping: dict[int, int] = {}
    return [-1 if lbl < 0 else mapping.setdefault(int(lbl), len(mapping)) for lbl in labels]


def test_kdtree_and_grid_pairs_are_identical_per_segment() -> None:
    rng = np.random.default_rng(5)
    p = torch.from_numpy(rng.uniform(0, 1, (2000, 3)).astype(np.float32))
    seg = torch.from_numpy(rng.integers(0, 4, 2000))
    a1, b1 = radius_pairs(p, 0.07, seg)
    a2, b2 = radius_pairs_kdtree(p, 0.07, seg)
    norm = lambda a, b: set(zip(torch.minimum(a, b).tolist(), torch.maximum(a, b).tolist(), strict=True))  # noqa: E731
    assert norm(a1, b1) == norm(a2, b2) and len(a1) == len(a2)
    assert all(seg[i] == seg[j] for i, j in norm(a2, b2))
    with pytest.raises(InvalidInput, match="neighbours"):
        dbscan(p, 0.1, 2, neighbours="octree")  # type: ignore[arg-type]


def test_radius_pairs_exact_against_brute_force() -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, (300, 3))
    s, d = radius_pairs(torch.from_numpy(p), 0.15, torch.zeros(300, dtype=torch.long))
    got = {(min(a, b), max(a, b)) for a, b in zip(s.tolist(), d.tolist(), strict=True)}
    dist = np.linalg.norm(p[:, None] - p[None], axis=2)
    i, j = np.nonzero(np.triu(dist <= 0.15, k=1))
    assert got == set(zip(i.tolist(), j.tolist(), strict=True))
    assert len(s) == len(got)  # each pair once


def test_keep_largest_clusters() -> None:
    labels = torch.tensor([0, 0, 0, 0, 1, -1, 2, 2, 3])
    seg = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1, 1])
    keep = keep_largest_clusters(labels, seg, min_ratio=0.6)
    assert keep.tolist() == [True, True, True, True, False, False, True, True, False]
    assert (
        keep_largest_clusters(torch.full((3,), -1), torch.zeros(3, dtype=torch.long)).tolist() == [False] * 3
    )


def test_bad_input_raises_invalid_input() -> None:
    with pytest.raises(InvalidInput, match="shape"):
        dbscan(torch.zeros(4, 2), 0.1, 2)
    with pytest.raises(InvalidInput, match="eps"):
        dbscan(torch.zeros(4, 3), 0.0, 2)
    with pytest.raises(InvalidInput, match="finite"):
        dbscan(torch.tensor([[float("nan"), 0.0, 0.0]]), 0.1, 1)


def test_lattice_offsets_are_the_forward_half_of_the_integer_ball() -> None:
    assert [len(lattice_offsets(r)) for r in (1, 1.75, 2, 2.5)] == [3, 13, 16, 40]
    for r in (1, 1.5, 2.5):
        offs = lattice_offsets(r)
        assert all(o > (0, 0, 0) and sum(x * x for x in o) <= r * r for o in offs)
        assert not {tuple(-x for x in o) for o in offs} & set(offs)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", range(10))
def test_lattice_dbscan_equals_sklearn_with_weights(seed: int, device: str) -> None:
    rng = np.random.default_rng(100 + seed)
    cells = np.unique(rng.integers(-5, int(rng.integers(4, 25)), (int(rng.integers(1, 900)), 3)), axis=0)
    weights = rng.integers(1, 4, len(cells)).astype(np.float64)
    # Radii away from sqrt(integer) boundaries, where float rounding decides sklearn's own pairs.
    radius = float(rng.choice([1.0, 1.5, 1.75, 2.0, 2.5, 3.2]))
    min_points = int(rng.integers(1, 12))
    ref = DBSCAN(eps=radius, min_samples=min_points).fit(cells.astype(float), sample_weight=weights).labels_
    got = lattice_dbscan(
        torch.from_numpy(cells).to(device), radius, min_points, weights=torch.from_numpy(weights).to(device)
    )
    np.testing.assert_array_equal(got.cpu().numpy(), ref)
    unweighted = lattice_dbscan(torch.from_numpy(cells).to(device), radius, min_points).cpu().numpy()
    np.testing.assert_array_equal(
        unweighted, DBSCAN(eps=radius, min_samples=min_points).fit(cells.astype(float)).labels_
    )


def test_lattice_dbscan_batch_equals_per_segment_runs() -> None:
    rng = np.random.default_rng(5)
    cells = rng.integers(0, 12, (1500, 3))
    seg = rng.integers(0, 4, 1500)
    key = np.unique(np.c_[seg, cells], axis=0)
    seg, cells = key[:, 0], key[:, 1:]
    got = lattice_dbscan(torch.from_numpy(cells), 1.75, 6, torch.from_numpy(seg)).numpy()
    for s in range(4):
        ix = seg == s
        ref = DBSCAN(eps=1.75, min_samples=6).fit(cells[ix].astype(float)).labels_
        assert _canon(got[ix]) == _canon(ref)
        assert (got[ix] >= 0).any() and not set(got[ix][got[ix] >= 0]) & set(got[~ix][got[~ix] >= 0])


def test_lattice_dbscan_bad_input() -> None:
    with pytest.raises(InvalidInput, match="distinct"):
        lattice_dbscan(torch.tensor([[0, 0, 0], [0, 0, 0]]), 1.0, 1)
    with pytest.raises(InvalidInput, match="integer"):
        lattice_dbscan(torch.zeros(2, 3), 1.0, 1)
    with pytest.raises(InvalidInput, match="radius"):
        lattice_dbscan(torch.tensor([[0, 0, 0]]), 0.5, 1)
    assert lattice_dbscan(torch.zeros((0, 3), dtype=torch.long), 1.0, 1).shape == (0,)


def test_cell_dbscan_never_splits_what_point_dbscan_joins() -> None:
    rng = np.random.default_rng(3)
    # Two noisy surfaces 30 cm apart, a thin bar, and scattered flying points.
    u = rng.uniform(0, 1, (3000, 2))
    plane = np.c_[u, 0.02 * rng.normal(size=3000)]
    plane2 = np.c_[u[:1500] * 0.5, 0.3 + 0.02 * rng.normal(size=1500)]
    bar = np.c_[np.linspace(0, 1, 200), np.full(200, 1.5), np.zeros(200)]
    flying = rng.uniform(-1, 2, (40, 3)) + np.array([0.0, 0.0, 1.0])
    points = np.concatenate([plane, plane2, bar, flying]).astype(np.float32)
    eps, min_points = 0.05, 5
    sk = DBSCAN(eps=eps, min_samples=min_points).fit(points)
    cells = cell_dbscan(torch.from_numpy(points), eps, min_points).numpy()
    core = np.zeros(len(points), bool)
    core[sk.core_sample_indices_] = True
    for lbl in np.unique(sk.labels_[sk.labels_ >= 0]):
        got = np.unique(cells[core & (sk.labels_ == lbl)])
        assert len(got) == 1 and got[0] >= 0
    # The surfaces stay apart, and the far flying points are noise.
    assert cells[0] != cells[3000] and cells[0] >= 0 and cells[3000] >= 0
    assert (cells[-40:] == -1).mean() > 0.9


def test_cell_dbscan_equals_lattice_dbscan_of_weighted_cells() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(0, 0.5, (2000, 3)).astype(np.float32)
    seg = rng.integers(0, 3, 2000)
    got = cell_dbscan(torch.from_numpy(points), 0.05, 8, torch.from_numpy(seg)).numpy()
    cells = np.floor(points / np.float32(0.05)).astype(np.int64)
    key, inverse, counts = np.unique(np.c_[seg, cells], axis=0, return_inverse=True, return_counts=True)
    for s in range(3):
        ix = key[:, 0] == s
        ref = DBSCAN(eps=1.75, min_samples=8).fit(key[ix, 1:].astype(float), sample_weight=counts[ix]).labels_
        per_point = np.full(len(key), -2)
        per_point[ix] = ref
        pts = seg == s
        assert _canon(got[pts]) == _canon(per_point[inverse.ravel()][pts])
