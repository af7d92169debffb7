"""3D geometry of segments: back-projection, voxelization, the box descriptor, touching pairs.

A segment's ``descriptor`` is ``service.descriptor.box_descriptor``, the same gravity-aligned box as an
object's (``h`` is the height), so the GNN reads segment and object descriptors alike. ``oriented_box`` is
the full 3D PCA box of a point set, computed with numpy, not with open3d's ``get_oriented_bounding_box``: open3d
builds it from a convex hull (qhull), which fails or is unstable on the flat and nearly collinear point
sets that table tops, walls and thin objects produce, and it costs a hull per segment. PCA is deterministic
(axes sorted by variance, signs fixed), works for any number of points >= 1 and needs no extra dependency.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from service.descriptor import box_descriptor as descriptor  # noqa: F401  (the one descriptor)
from service.errors import InvalidInput
from service.records import TOUCH_PADDING


def backproject(
    depth: Float[np.ndarray, "H W"],
    K: Float[np.ndarray, "3 3"],
    T_world_cam: Float[np.ndarray, "4 4"],
    vs: Int[np.ndarray, " N"],
    us: Int[np.ndarray, " N"],
) -> Float[np.ndarray, "N 3"]:
    """World coordinates of pixels ``(v, u)`` from metric depth, camera frame OpenCV's.

    Shapes:
        depth: (H, W); vs, us: (N,) pixel rows and columns; returns (N, 3) float32.
    """
    z = depth[vs, us].astype(np.float64)
    x = (us.astype(np.float64) - K[0, 2]) * z / K[0, 0]
    y = (vs.astype(np.float64) - K[1, 2]) * z / K[1, 1]
    pc = np.stack([x, y, z], axis=1)
    pw = pc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return pw.astype(np.float32)


def world_point_map(
    depth: Float[np.ndarray, "H W"], K: Float[np.ndarray, "3 3"], T_world_cam: Float[np.ndarray, "4 4"]
) -> Float[np.ndarray, "H W 3"]:
    """World point of every pixel (float32), computed once per frame so that overlapping masks share it.

    Shapes:
        depth: (H, W) -> (H, W, 3) float32
    """
    h, w = depth.shape
    z = depth.astype(np.float32)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(K[0, 2])) * (z / np.float32(K[0, 0]))
    y = (v - np.float32(K[1, 2])) * (z / np.float32(K[1, 1]))
    R = T_world_cam[:3, :3].astype(np.float32)
    t = T_world_cam[:3, 3].astype(np.float32)
    out = np.empty((h, w, 3), np.float32)
    for r in range(3):
        out[..., r] = R[r, 0] * x + R[r, 1] * y + R[r, 2] * z + t[r]
    return out


def voxel_downsample(
    points: Float[Tensor, "N 3"],
    segment_ids: Int[Tensor, " N"],
    voxel_size: float,
) -> tuple[Float[Tensor, "M 3"], Int[Tensor, "M 3"], Int[Tensor, " M"]]:
    """Mean point per occupied (segment, voxel) cell, with the cell and its segment.

    Returns:
        (points, cells, segment ids) of the occupied cells, sorted by segment then cell; cells are
        ``floor(p / voxel_size)`` (int32).

    Shapes:
        points: (N, 3); segment_ids: (N,); returns (M, 3) float32, (M, 3) int32, (M,) int64.
    """
    device = points.device
    if points.shape[0] == 0:
        return (
            torch.empty((0, 3), dtype=torch.float32, device=device),
            torch.empty((0, 3), dtype=torch.int32, device=device),
            torch.empty(0, dtype=torch.long, device=device),
        )
    if device.type == "cpu":
        means_np, cells_np, sid_np = voxel_downsample_np(
            points.detach().numpy(), segment_ids.numpy(), voxel_size
        )
        return torch.from_numpy(means_np), torch.from_numpy(cells_np), torch.from_numpy(sid_np)
    cells = torch.floor(points / voxel_size).to(torch.long)
    seg = segment_ids.to(torch.long)
    # One int64 key per (segment, cell): sorting a 1-D key is much faster than torch.unique(dim=0).
    lo = cells.min(dim=0).values
    rel = cells - lo
    dims = rel.max(dim=0).values + 1
    sx, sy, sz = int(dims[0]), int(dims[1]), int(dims[2])
    if float(int(seg.max()) + 1) * sx * sy * sz >= 2**62:
        raise InvalidInput(f"voxel grid too large for voxel_size={voxel_size} over these points")
    key = ((seg * sx + rel[:, 0]) * sy + rel[:, 1]) * sz + rel[:, 2]
    uniq, inverse = torch.unique(key, return_inverse=True)
    m = uniq.numel()
    sums = torch.zeros((m, 3), dtype=points.dtype, device=device).index_add_(0, inverse, points)
    counts = torch.zeros(m, dtype=points.dtype, device=device).index_add_(
        0, inverse, torch.ones_like(points[:, 0])
    )
    means = (sums / counts[:, None]).to(torch.float32)
    cz = uniq % sz
    cy = torch.div(uniq, sz, rounding_mode="floor") % sy
    cx = torch.div(uniq, sz * sy, rounding_mode="floor") % sx
    sid = torch.div(uniq, sz * sy * sx, rounding_mode="floor")
    out_cells = torch.stack([cx, cy, cz], dim=1) + lo
    return means, out_cells.to(torch.int32), sid


def voxel_downsample_np(
    points: Float[np.ndarray, "N 3"], segment_ids: Int[np.ndarray, " N"], voxel_size: float
) -> tuple[Float[np.ndarray, "M 3"], Int[np.ndarray, "M 3"], Int[np.ndarray, " M"]]:
    """``voxel_downsample`` in numpy (its CPU path): numpy's SIMD argsort and ``reduceat`` over the sorted
    points are several times faster than torch's unique and ``index_add_`` on a CPU.

    Shapes:
        points: (N, 3), N >= 1; segment_ids: (N,); returns (M, 3) float32, (M, 3) int32, (M,) int64.
    """
    step = points.dtype.type(voxel_size)  # divide in the points' dtype, as the torch path does
    # Column by column: reductions along axis 0 of an (N, 3) array are strided and several times slower.
    cols = [np.floor(points[:, k] / step).astype(np.int64) for k in range(3)]
    seg = segment_ids.astype(np.int64, copy=False)
    lo = [int(c.min()) for c in cols]
    dims = [int(c.max()) - low + 1 for c, low in zip(cols, lo, strict=True)]
    sx, sy, sz = dims
    if float(int(seg.max()) + 1) * sx * sy * sz >= 2**62:
        raise InvalidInput(f"voxel grid too large for voxel_size={voxel_size} over these points")
    key = ((seg * sx + (cols[0] - lo[0])) * sy + (cols[1] - lo[1])) * sz + (cols[2] - lo[2])
    order = np.argsort(key)
    sk = key[order]
    new_cell = np.empty(sk.size, dtype=bool)
    new_cell[0] = True
    np.not_equal(sk[1:], sk[:-1], out=new_cell[1:])
    first = np.flatnonzero(new_cell)
    group = np.cumsum(new_cell) - 1
    counts = np.bincount(group).astype(np.float64)
    ps = points[order]
    # bincount sums in float64, one coordinate at a time: faster than a 2-D reduceat.
    means = np.empty((first.size, 3), dtype=np.float32)
    out_cells = np.empty((first.size, 3), dtype=np.int32)
    rep = order[first]
    for k in range(3):
        means[:, k] = np.bincount(group, weights=ps[:, k]) / counts
        out_cells[:, k] = cols[k][rep]
    return means, out_cells, seg[rep]


def oriented_box(
    points: Float[np.ndarray, "N 3"],
) -> tuple[Float[np.ndarray, 3], Float[np.ndarray, "3 3"], Float[np.ndarray, 3]]:
    """PCA oriented bounding box: (centre, axes as columns sorted by decreasing variance, extents along them).

    Shapes:
        points: (N, 3), N >= 1; returns (3,), (3, 3), (3,).
    """
    p = points.astype(np.float64)
    mean = p.mean(axis=0)
    q = p - mean
    if p.shape[0] < 3:
        axes = np.eye(3)
    else:
        cov = q.T @ q / p.shape[0]
        _w, v = np.linalg.eigh(cov)
        axes = v[:, ::-1]
        # Deterministic signs: the largest component of each axis positive; right-handed.
        signs = np.sign(axes[np.argmax(np.abs(axes), axis=0), np.arange(3)])
        signs[signs == 0] = 1.0
        axes = axes * signs
        if np.linalg.det(axes) < 0:
            axes[:, 2] = -axes[:, 2]
    local = q @ axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre = mean + axes @ ((lo + hi) / 2.0)
    return centre, axes, hi - lo


def touching_pairs(
    bbox_min: Float[np.ndarray, "S 3"],
    bbox_max: Float[np.ndarray, "S 3"],
    touch_padding: float = TOUCH_PADDING,
) -> Int[np.ndarray, "P 2"]:
    """Pairs ``(i, j)``, ``i < j``, whose axis-aligned boxes padded by ``touch_padding`` on every side intersect.

    Shapes:
        bbox_min, bbox_max: (S, 3); returns (P, 2) int64, sorted lexicographically.
    """
    s = bbox_min.shape[0]
    if s < 2:
        return np.zeros((0, 2), dtype=np.int64)
    lo = bbox_min - touch_padding
    hi = bbox_max + touch_padding
    overlap = np.all((lo[:, None, :] <= hi[None, :, :]) & (lo[None, :, :] <= hi[:, None, :]), axis=2)
    i, j = np.nonzero(np.triu(overlap, k=1))
    return np.stack([i, j], axis=1).astype(np.int64)
