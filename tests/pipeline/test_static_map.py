"""Static-map filter: depth on a known mesh is dropped, depth in front of it is kept."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from service.errors import InvalidInput
from service.pipeline.static_map import StaticMapConfig
from service.records import Frame


def _wall_mesh(path: Path, z: float) -> None:
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(
        np.array([[-10, -10, z], [10, -10, z], [10, 10, z], [-10, 10, z]], float)
    )
    mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    o3d.io.write_triangle_mesh(str(path), mesh)


def _frame(depth: np.ndarray) -> Frame:
    h, w = depth.shape
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    return Frame(0, 0.0, np.zeros((h, w, 3), np.uint8), depth, K, np.eye(4))


def test_points_on_the_mesh_are_removed_others_kept(tmp_path: Path) -> None:
    _wall_mesh(tmp_path / "wall.ply", 3.0)
    depth = np.full((40, 60), 3.0, np.float32)  # the wall plane z = 3 in the camera (= world) frame
    depth[10:20, 10:20] = 2.0  # a box in front of the wall
    depth[30:35, 40:50] = 3.2  # behind the wall (beyond tolerance): not static
    depth[0, 0] = 0.0
    filt = StaticMapConfig(mesh=tmp_path / "wall.ply", tolerance=0.05).build()
    static = filt.static_mask(_frame(depth))
    assert not static[10:20, 10:20].any()
    assert not static[30:35, 40:50].any()
    assert not static[0, 0]
    expected = depth == 3.0
    np.testing.assert_array_equal(static, expected)
    out = filt.apply(_frame(depth))
    assert (out[expected] == 0).all() and (out[10:20, 10:20] == 2.0).all()


def test_missing_mesh_is_invalid_input(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="does not exist"):
        StaticMapConfig(mesh=tmp_path / "nope.ply").build()
