"""Hand-made local graphs: boxes of voxels with given features, for tests and the mapping benchmark.

They are built exactly like the pipeline's output (voxel cells, points at cell centres, boxes, the
descriptor, touching pairs from boxes padded by 5 cm), so the mapper cannot tell them from real frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.mapping import geometry as geo
from service.records import LocalGraph, LocalSegment


def box_segment(
    bmin: Sequence[float],
    bmax: Sequence[float],
    dense: np.ndarray,
    semantic: np.ndarray,
    voxel_size: float,
    *,
    view_score: float = 1.0,
    shell: bool = False,
) -> LocalSegment:
    """A segment filling the box [bmin, bmax) with voxels (only its surface when ``shell``)."""
    lo = np.floor(np.asarray(bmin, dtype=np.float64) / voxel_size + 1e-9).astype(np.int64)
    hi = np.ceil(np.asarray(bmax, dtype=np.float64) / voxel_size - 1e-9).astype(np.int64) - 1
    hi = np.maximum(hi, lo)
    axes = [np.arange(lo[i], hi[i] + 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if shell:
        on = np.any((grid == lo) | (grid == hi), axis=1)
        grid = grid[on]
    voxels = grid.astype(np.int32)
    points = ((voxels.astype(np.float64) + 0.5) * voxel_size).astype(np.float32)
    return LocalSegment(
        mask=np.zeros((1, 1), dtype=bool),
        pixel_box=(0, 0, 0, 0),
        points=points,
        voxels=voxels,
        centroid=points.mean(axis=0).astype(np.float32),
        bbox_min=(voxels.min(axis=0) * voxel_size).astype(np.float32),
        bbox_max=((voxels.max(axis=0) + 1) * voxel_size).astype(np.float32),
        descriptor=geo.descriptor(points),
        dense=geo.normalise(dense),
        semantic=geo.normalise(semantic),
        view_score=float(view_score),
        n_pixels=int(voxels.shape[0]),
    )


def touching_pairs(segments: Sequence[LocalSegment], padding: float = 0.05) -> np.ndarray:
    """Index pairs (i < j) whose boxes padded by ``padding`` intersect.

    Shapes:
        -> (P, 2) int64.
    """
    if len(segments) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    lo = np.stack([s.bbox_min for s in segments]) - padding
    hi = np.stack([s.bbox_max for s in segments]) + padding
    ok = np.all((lo[:, None, :] <= hi[None, :, :]) & (lo[None, :, :] <= hi[:, None, :]), axis=2)
    i, j = np.nonzero(np.triu(ok, k=1))
    return np.stack([i, j], axis=1).astype(np.int64)


def local_graph(
    frame: int, segments: Sequence[LocalSegment], *, touching: np.ndarray | None = None
) -> LocalGraph:
    """A local graph of ``segments`` at frame ``frame`` (identity pose, a 640x480 camera)."""
    K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
    return LocalGraph(
        frame_index=frame,
        timestamp=frame / 30.0,
        T_world_cam=np.eye(4),
        K=K,
        width=640,
        height=480,
        segments=tuple(segments),
        touching=touching_pairs(segments)
        if touching is None
        else np.asarray(touching, dtype=np.int64).reshape(-1, 2),
    )


def unit(dim: int, seed: int) -> np.ndarray:
    """A deterministic random unit vector (a stand-in feature)."""
    return geo.normalise(np.random.default_rng(seed).standard_normal(dim).astype(np.float32))


def jitter(v: np.ndarray, amount: float, seed: int) -> np.ndarray:
    """``v`` perturbed by noise of relative size ``amount``, renormalised (another view of the same object)."""
    n = np.random.default_rng(seed).standard_normal(v.shape[0]).astype(np.float32)
    return geo.normalise(v + amount * geo.normalise(n))
