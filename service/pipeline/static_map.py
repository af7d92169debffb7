"""Optional static-map filter (Section 5 of the paper): depth points that lie on a known mesh of the building
(walls, floor) are dropped before segmentation, mimicking a panoptic "stuff" filter. Ray casting with open3d:
each pixel's ray from the camera hits the mesh at some range; a measurement within ``tolerance`` of that
range is on the static map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from jaxtyping import Float
from pydantic import BaseModel, ConfigDict, Field

from service.errors import InvalidInput
from service.records import Frame


class StaticMapConfig(BaseModel):
    """A triangle mesh of the static environment, in the world frame of the poses."""

    model_config = ConfigDict(extra="forbid")

    mesh: Path
    """Mesh file open3d reads (.ply, .obj, .stl, .off, .gltf)."""
    tolerance: float = Field(default=0.05, gt=0)
    """A measured range within this distance (metres) of the mesh along the ray is static."""

    def build(self) -> StaticMapFilter:
        return StaticMapFilter.from_file(self.mesh, self.tolerance)


class StaticMapFilter:
    """Ray-casting scene of the static mesh; ``apply`` returns a depth with static pixels set to 0."""

    def __init__(self, vertices: Float[np.ndarray, "V 3"], triangles: np.ndarray, tolerance: float) -> None:
        import open3d as o3d

        if len(vertices) == 0 or len(triangles) == 0:
            raise InvalidInput("static map mesh has no triangles")
        self.tolerance = float(tolerance)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )

    @classmethod
    def from_file(cls, path: Path, tolerance: float) -> StaticMapFilter:
        import open3d as o3d

        if not Path(path).is_file():
            raise InvalidInput(f"static map mesh {path} does not exist; expected a mesh file open3d reads")
        mesh = o3d.io.read_triangle_mesh(Path(path))
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles), tolerance)

    def static_mask(self, frame: Frame) -> np.ndarray:
        """Pixels whose depth lies on the static mesh.

        Shapes:
            returns (H, W) bool
        """
        import open3d as o3d

        depth = np.nan_to_num(frame.depth.astype(np.float32), nan=0.0)
        h, w = depth.shape
        vs, us = np.nonzero(depth > 0)
        if vs.size == 0:
            return np.zeros((h, w), dtype=bool)
        K, T = frame.K, frame.T_world_cam
        d_cam = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones(vs.size)], axis=1)
        norm = np.linalg.norm(d_cam, axis=1)
        ranges = depth[vs, us] * norm
        d_world = (d_cam / norm[:, None]) @ T[:3, :3].T
        origin = np.broadcast_to(T[:3, 3], d_world.shape)
        rays = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(np.concatenate([origin, d_world], axis=1), dtype=np.float32)
        )
        t_hit = self._scene.cast_rays(rays)["t_hit"].numpy()
        on = np.isfinite(t_hit) & (np.abs(t_hit - ranges) <= self.tolerance)
        out = np.zeros((h, w), dtype=bool)
        out[vs[on], us[on]] = True
        return out

    def apply(self, frame: Frame) -> Float[np.ndarray, "H W"]:
        """The frame's depth with static pixels set to 0 (no measurement)."""
        depth = frame.depth.astype(np.float32, copy=True)
        depth[self.static_mask(frame)] = 0.0
        return depth
