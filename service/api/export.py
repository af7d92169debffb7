"""Map export as a binary PLY point cloud: one point per occupied voxel centre, coloured by instance."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import Int, UInt8


def instance_colours(n: int) -> UInt8[np.ndarray, "n 3"]:
    """Distinct, deterministic colours: golden-ratio hues at full saturation.

    Shapes:
        -> (n, 3) uint8 RGB.
    """
    h = (np.arange(n) * 0.618033988749895) % 1.0
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    v, s = 0.95, 0.8
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([np.full(n, v), t, np.full(n, p)], 1),
            np.stack([q, np.full(n, v), np.full(n, p)], 1),
            np.stack([np.full(n, p), np.full(n, v), t], 1),
            np.stack([np.full(n, p), q, np.full(n, v)], 1),
            np.stack([t, np.full(n, p), np.full(n, v)], 1),
            np.stack([np.full(n, v), np.full(n, p), q], 1),
        ],
        0,
    )
    rgb = table[i, np.arange(n)] if n else np.zeros((0, 3))
    return np.round(rgb * 255).astype(np.uint8)


def ply_bytes(voxels_per_object: Sequence[Int[np.ndarray, "M 3"]], voxel_size: float) -> bytes:
    """Binary little-endian PLY with x, y, z (float32, metres), red, green, blue (uint8), instance (int32).

    Shapes:
        voxels_per_object: one (M_i, 3) int array of voxel cells per object; point = (cell + 0.5) * voxel_size.
    """
    colours = instance_colours(len(voxels_per_object))
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("instance", "<i4"),
        ]
    )
    parts = []
    for k, cells in enumerate(voxels_per_object):
        cells = np.asarray(cells).reshape(-1, 3)
        arr = np.empty(len(cells), dtype=dtype)
        pts = (cells.astype(np.float64) + 0.5) * voxel_size
        arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        arr["red"], arr["green"], arr["blue"] = colours[k]
        arr["instance"] = k
        parts.append(arr)
    data = np.concatenate(parts) if parts else np.empty(0, dtype=dtype)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment ssg map export: voxel centres coloured by instance\n"
        f"element vertex {len(data)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int instance\nend_header\n"
    )
    return header.encode("ascii") + data.tobytes()
