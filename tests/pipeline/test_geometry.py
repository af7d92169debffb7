"""Back-projection, voxelization, the oriented-box descriptor and touching pairs."""

from __future__ import annotations

import numpy as np
import torch

from service.pipeline.geometry import (
    backproject,
    descriptor,
    oriented_box,
    touching_pairs,
    voxel_downsample,
    world_point_map,
)

K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])


def test_backproject_inverts_projection_under_a_pose() -> None:
    T = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [1.0, 2.0, 0.5]
    depth = np.full((80, 100), 2.0, dtype=np.float32)
    vs, us = np.array([40, 0, 79]), np.array([50, 0, 99])
    pw = backproject(depth, K, T, vs, us)
    assert pw.dtype == np.float32
    pc = (pw - T[:3, 3]) @ T[:3, :3]  # back to camera
    np.testing.assert_allclose(pc[:, 2], 2.0, atol=1e-5)
    np.testing.assert_allclose(pc[:, 0] / pc[:, 2] * 100 + 50, us, atol=1e-3)
    np.testing.assert_allclose(pc[:, 1] / pc[:, 2] * 100 + 40, vs, atol=1e-3)
    np.testing.assert_allclose(pw[0], [1.0, 2.0, 2.5], atol=1e-5)  # the principal ray


def test_voxel_downsample_means_per_segment_and_cell() -> None:
    pts = torch.tensor([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.05, 0.0, 0.0], [0.01, 0.01, 0.01]])
    seg = torch.tensor([0, 0, 0, 1])
    mean, cells, sid = voxel_downsample(pts, seg, 0.04)
    assert sid.tolist() == [0, 0, 1]
    assert cells.dtype == torch.int32
    assert cells.tolist() == [[0, 0, 0], [1, 0, 0], [0, 0, 0]]
    np.testing.assert_allclose(
        mean.numpy(), [[0.02, 0.01, 0.01], [0.05, 0, 0], [0.01, 0.01, 0.01]], atol=1e-6
    )
    m, c, s = voxel_downsample(torch.zeros((0, 3)), torch.zeros(0, dtype=torch.long), 0.1)
    assert m.shape == (0, 3) and c.shape == (0, 3) and s.shape == (0,)


def test_descriptor_of_a_rotated_box() -> None:
    # A regular grid, so that the PCA axes are exactly the box axes.
    g = [np.linspace(-h, h, n) for h, n in ((1.0, 21), (0.5, 11), (0.2, 5))]
    local = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pts = (local @ R.T + np.array([3.0, -1.0, 0.5])).astype(np.float32)
    d = descriptor(pts)
    assert d.shape == (11,) and d.dtype == np.float32
    np.testing.assert_allclose(d[:3], [3.0, -1.0, 0.5], atol=1e-3)
    np.testing.assert_allclose(d[6:9], [2.0, 1.0, 0.4], atol=1e-3)
    assert d[9] == d[6]
    np.testing.assert_allclose(d[10], 0.8, rtol=1e-3)
    np.testing.assert_allclose(d[5], np.sqrt(np.mean(g[2] ** 2)), rtol=1e-4)  # spread along z


def test_oriented_box_degenerate_sets() -> None:
    c, axes, ext = oriented_box(np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(c, [1, 2, 3])
    np.testing.assert_allclose(ext, 0)
    flat = np.array([[x, y, 0.0] for x in np.linspace(0, 1, 11) for y in np.linspace(0, 0.5, 6)])
    c, axes, ext = oriented_box(flat)
    np.testing.assert_allclose(ext, [1.0, 0.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.abs(axes.T @ axes), np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) > 0


def test_touching_pairs_with_5cm_padding() -> None:
    lo = np.array([[0.0, 0, 0], [1.09, 0, 0], [1.11, 0, 0], [5, 5, 5]])
    hi = np.array([[1.0, 1, 1], [2.0, 1, 1], [2.0, 1, 1], [6, 6, 6]])
    # Gap 0.09 <= 0.1 (two paddings) touches, gap 0.11 does not.
    assert touching_pairs(lo, hi).tolist() == [[0, 1], [1, 2]]
    assert touching_pairs(lo[:1], hi[:1]).shape == (0, 2)


def test_world_point_map_equals_backproject() -> None:
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 6.0, (30, 40)).astype(np.float32)
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    T[:3, 3] = [0.5, -2.0, 1.0]
    vs, us = np.nonzero(np.ones((30, 40), bool))
    np.testing.assert_allclose(
        world_point_map(depth, K, T)[vs, us], backproject(depth, K, T, vs, us), atol=1e-5
    )
