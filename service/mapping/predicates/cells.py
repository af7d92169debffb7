"""What the predicate rules read of an object: its cells in the up frame as sorted packed keys, and the
box-restricted key lookups the rules' contact tests are made of (``service.mapping.predicates.rules``).

Keys are ``geometry.pack_raw``'s (21 bits per axis, x highest, z lowest), so the keys of one x column of a
box with y in a range form one contiguous run of a sorted key array: a box query costs what the box holds.
"""

from __future__ import annotations

import math

import numpy as np

from service.mapping.config import RulesPredicateConfig
from service.mapping.geometry import pack_raw
from service.records import ObjectState

SAMPLE = 512
"""Cells an object's extents, centre and footprint axis are measured on (an even sample above it)."""
MAX_ZONE = 1024
"""Cells of each side a CLOSE_BY distance is measured on (an even sample above it)."""
KX, KY = 1 << 42, 1 << 21
"""Key increments of one cell along x and y (``geometry.pack_raw``: 21 bits per axis, z lowest)."""
OFF, MASK = 1 << 20, (1 << 21) - 1


def up_rotation(up: tuple[float, float, float] | np.ndarray) -> np.ndarray | None:
    """A rotation whose third row is the unit up axis (``None`` for +z: the world frame is the up frame).

    Shapes:
        up: (3,) -> (3, 3) rows (x', y', up) orthonormal, right-handed.
    """
    u = np.asarray(up, np.float64).reshape(3)
    n = float(np.linalg.norm(u))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"the up axis must be a non-zero finite vector, got {tuple(u.tolist())}")
    u = u / n
    if np.allclose(u, (0.0, 0.0, 1.0), atol=1e-9):
        return None
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - u * float(helper @ u)
    x /= np.linalg.norm(x)
    y = np.cross(u, x)
    return np.stack([x, y, u])


def offsets(cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets within ``cells`` voxels (the origin first) and their lengths, in cells.

    Shapes:
        -> (K, 3) int64, (K,) float64.
    """
    r = math.floor(cells + 1e-9)
    g = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    n = np.linalg.norm(g, axis=1)
    keep = n <= cells + 1e-9
    order = np.argsort(n[keep], kind="stable")
    return g[keep][order].astype(np.int64), n[keep][order]


def key_delta(off: np.ndarray) -> np.ndarray:
    """Packed-key increments of cell offsets."""
    return off[:, 0] * KX + off[:, 1] * KY + off[:, 2]


def sample(cells: np.ndarray, n: int) -> np.ndarray:
    """An even sample of ``n`` rows (all below ``n``): every 7919th modulo the count, which does not alias with
    the layers of key-sorted cells as a plain stride does."""
    if len(cells) <= n:
        return cells
    return cells[(np.arange(n, dtype=np.int64) * 7919) % len(cells)]


class Shape:
    """What the rules read of one object, in the up frame: its cells (``z`` along the up axis) as sorted packed
    keys, robust extents, footprint axis and class (module docstring). Computed once per object state."""

    __slots__ = (
        "axis",
        "bottom",
        "centre",
        "cmax",
        "cmin",
        "e1",
        "e2",
        "fixture",
        "flat",
        "h",
        "hi",
        "keys",
        "lo",
        "sample",
        "state",
        "structure",
    )

    def __init__(
        self,
        s: ObjectState,
        voxel: float,
        rot: np.ndarray | None,
        c: RulesPredicateConfig,
    ):
        self.state = s
        cells = np.asarray(s.voxels).reshape(-1, 3)
        if rot is not None:
            # Re-voxelized in the up frame: the contact tests run on cells along the up axis.
            cells = np.floor((cells + 0.5) @ rot.T).astype(np.int64)
        keys = pack_raw(cells)
        if len(keys) > 1 and not bool(np.all(keys[1:] > keys[:-1])):
            keys, first = np.unique(keys, return_index=True)
            cells = cells[first]
        self.keys = keys
        n = len(cells)
        # Per column: numpy's axis-0 reductions over (n, 3) rows are several times slower.
        self.cmin = tuple(int(cells[:, k].min()) for k in range(3)) if n else (0, 0, 0)
        self.cmax = tuple(int(cells[:, k].max()) for k in range(3)) if n else (0, 0, 0)
        pts = (sample(cells, SAMPLE) + 0.5) * voxel
        self.sample = pts
        self.centre = pts.mean(axis=0) if n else np.zeros(3)
        # The footprint's principal axis (closed form of the 2 x 2 covariance), pointing to +x.
        dx, dy = pts[:, 0] - self.centre[0], pts[:, 1] - self.centre[1]
        theta = 0.5 * math.atan2(2.0 * float(dx @ dy), float(dx @ dx) - float(dy @ dy))
        axis = np.array([math.cos(theta), math.sin(theta)])
        if axis[0] < 0 or (axis[0] == 0 and axis[1] < 0):
            axis = -axis
        self.axis = axis
        xy = np.column_stack([dx, dy])
        # Robust extents (module docstring) along x, y, z and the footprint's principal axes, in one sort.
        cols = (
            np.column_stack([pts, xy @ axis, xy @ np.array([-axis[1], axis[0]])]) if n else np.zeros((1, 5))
        )
        cols.sort(axis=0)
        m = len(cols)
        i_lo, i_hi = (0, m - 1) if m < 100 else (int(0.02 * (m - 1)), math.ceil(0.98 * (m - 1)))
        lo, hi = cols[i_lo], cols[i_hi]
        self.lo, self.hi = lo[:3], hi[:3]
        self.h = float(hi[2] - lo[2]) + voxel
        e1, e2 = (float(hi[k] - lo[k]) + voxel for k in (3, 4)) if n else (0.0, 0.0)
        self.e1, self.e2 = max(e1, e2), min(e1, e2)
        big, thin = c.structure_min_m, c.structure_thin_m
        if self.e2 >= big and self.h <= thin:
            self.structure: str | None = "floor"
        elif self.h >= big and self.e1 >= big and self.e2 <= thin:
            self.structure = "wall"
        else:
            self.structure = None
        self.fixture = self.structure is not None or self.h >= c.fixture_height_m
        # Furniture stands (the generator places it upright); only smaller things lie.
        self.flat = self.h < c.flat_ratio * self.e1 and self.h < c.fixture_height_m
        # The bottom band (keys): cells within ``bottom_band_cells`` of the robust bottom; none for structures.
        zb = math.floor(lo[2] / voxel - 0.5 + c.bottom_band_cells + 1e-9)
        self.bottom = np.compress(cells[:, 2] <= zb, keys) if self.structure is None else keys[:0]

    def box(self, pad: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """The cell box of the object grown by ``pad`` cells."""
        return tuple(v - pad for v in self.cmin), tuple(v + pad for v in self.cmax)  # type: ignore[return-value]


def in_box(keys: np.ndarray, lo: tuple[int, int, int], hi: tuple[int, int, int]) -> np.ndarray:
    """The sorted packed ``keys`` whose cells lie in the cell box [lo, hi].

    Through the key order (x, then y, then z): one contiguous run of keys per x column of the box, so the cost
    follows the box, not the object.
    """
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    if x0 > x1 or y0 > y1 or z0 > z1 or not len(keys):
        return keys[:0]
    xs = np.arange(x0 + OFF, x1 + OFF + 1, dtype=np.int64) << 42
    i0 = keys.searchsorted(xs + (((y0 + OFF) << 21) | (z0 + OFF)))
    i1 = keys.searchsorted(xs + (((y1 + OFF) << 21) | (z1 + OFF)), side="right")
    n = i1 - i0
    if len(n) == 1:
        k = keys[int(i0[0]) : int(i1[0])]
    else:
        total = int(n.sum())
        if not total:
            return keys[:0]
        k = keys[np.repeat(i0 - (np.cumsum(n) - n), n) + np.arange(total, dtype=np.int64)]
    z = k & MASK
    return np.compress((z >= z0 + OFF) & (z <= z1 + OFF), k)


def clip(
    box: tuple[tuple[int, int, int], tuple[int, int, int]], sh: Shape
) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """``box`` intersected with the cell box of ``sh``."""
    lo = tuple(max(a, b) for a, b in zip(box[0], sh.cmin, strict=True))
    hi = tuple(min(a, b) for a, b in zip(box[1], sh.cmax, strict=True))
    return lo, hi  # type: ignore[return-value]


def near_box(c: np.ndarray, other: np.ndarray, pad: int) -> np.ndarray:
    """Which of the cells ``c`` lie within ``pad`` cells of the box of the cells ``other``."""
    lo = [int(other[:, k].min()) - pad for k in range(3)]
    hi = [int(other[:, k].max()) + pad for k in range(3)]
    m = (c[:, 0] >= lo[0]) & (c[:, 0] <= hi[0])
    m &= (c[:, 1] >= lo[1]) & (c[:, 1] <= hi[1])
    m &= (c[:, 2] >= lo[2]) & (c[:, 2] <= hi[2])
    return m


def has(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Membership of the packed keys ``q`` in the sorted ``keys``."""
    if not len(keys):
        return np.zeros(q.shape, bool)
    i = keys.searchsorted(q)
    np.minimum(i, len(keys) - 1, out=i)
    return keys[i] == q
