"""What the predicate rules read of an object: its cells in the up frame as sorted packed keys, and the
box-restricted key lookups the rules' contact tests are made of (``service.mapping.predicates.rules``).

Keys are ``geometry.pack_raw``'s (21 bits per axis, x highest, z lowest), so the keys of an x range form one
contiguous run of a sorted key array, found by two bisections; y and z are masks on that run, tested only
where the box cuts the object's own box.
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
LOW = (1 << 42) - 1
"""The y and z bits of a key."""
_PACK, _PACK0 = np.array([KX, KY, 1], np.int64), OFF * (KX + KY + 1)
_STEPS = np.arange(max(SAMPLE, MAX_ZONE), dtype=np.int64) * 7919
"""``sample``'s row steps for the common sizes (computed once)."""


Columns = tuple[np.ndarray, np.ndarray, np.ndarray]
"""The x, y and z of cells as int64 arrays (``columns``)."""
Box = tuple[tuple[int, int, int], tuple[int, int, int]]
"""A cell box: its lowest and highest cell, inclusive."""


def up_rotation(up: tuple[float, float, float] | np.ndarray) -> np.ndarray | None:
    """A rotation whose third row is the unit up axis (``None`` for +z: the world frame is the up frame).

    Shapes:
        up: (3,) -> (3, 3) rows (x', y', up) orthonormal, right-handed.
    """
    if isinstance(up, tuple) and up == (0.0, 0.0, 1.0):
        return None  # the common case, without numpy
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
    steps = _STEPS[:n] if n <= len(_STEPS) else np.arange(n, dtype=np.int64) * 7919
    return cells[steps % len(cells)]


class Shape:
    """What the rules read of one object, in the up frame: its cells (``z`` along the up axis) as sorted packed
    keys, robust extents, footprint axis and class (module docstring). Computed once per object state."""

    __slots__ = (
        "_bottom",
        "_boxes",
        "_cells",
        "axis",
        "band_top",
        "cbox",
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
        keys: np.ndarray | None = None,
    ):
        """``keys``: the sorted packed keys of ``s.voxels`` when the caller has them (not packed again)."""
        self.state = s
        cells = np.asarray(s.voxels).reshape(-1, 3)
        if rot is not None:
            # Re-voxelized in the up frame: the contact tests run on cells along the up axis.
            cells, keys = np.floor((cells + 0.5) @ rot.T).astype(np.int64), None
        if keys is None or len(keys) != len(cells):
            # ``pack_raw``'s keys; for a small object as one product (fewer numpy calls), exact below 2**20.
            keys = cells.astype(np.int64) @ _PACK + _PACK0 if len(cells) < 2048 else pack_raw(cells)
            if len(keys) > 1 and not bool((keys[1:] > keys[:-1]).all()):
                keys, first = np.unique(keys, return_index=True)
                cells = cells[first]
        n = len(keys)
        self.keys = keys
        if n:
            # x from the sorted keys; y and z per column (numpy's axis-0 reductions over (n, 3) rows are slower).
            y, z = cells[:, 1], cells[:, 2]
            lo_, hi_ = np.minimum.reduce, np.maximum.reduce
            self.cmin = (int(keys[0] >> 42) - OFF, int(lo_(y)), int(lo_(z)))
            self.cmax = (int(keys[-1] >> 42) - OFF, int(hi_(y)), int(hi_(z)))
        else:
            self.cmin = self.cmax = (0, 0, 0)
        self.cbox = (self.cmin, self.cmax)
        self._boxes: dict[int, Box] = {}
        pts = (sample(cells, SAMPLE) + 0.5) * voxel
        self.sample = pts
        m = len(pts)
        self.centre = pts.sum(axis=0) / m if n else np.zeros(3)  # the mean, without np.mean's overhead
        # The footprint's principal axis (closed form of the 2 x 2 covariance), pointing to +x.
        dx, dy = pts[:, 0] - float(self.centre[0]), pts[:, 1] - float(self.centre[1])
        theta = 0.5 * math.atan2(2.0 * float(dx @ dy), float(dx @ dx) - float(dy @ dy))
        ax, ay = math.cos(theta), math.sin(theta)
        if ax < 0 or (ax == 0 and ay < 0):
            ax, ay = -ax, -ay
        self.axis = np.array([ax, ay])
        # Robust extents (module docstring) along x, y, z and the footprint's principal axes, in one sort (of
        # contiguous rows).
        if n:
            xy = pts[:, :2] - self.centre[:2]  # (dx, dy) as rows
            cols = np.empty((5, m))
            cols[:3] = pts.T
            cols[3] = xy @ self.axis
            cols[4] = xy @ np.array([-ay, ax])
        else:
            cols, m = np.zeros((5, 1)), 1
        cols.sort(axis=1)
        i_lo, i_hi = (0, m - 1) if m < 100 else (int(0.02 * (m - 1)), math.ceil(0.98 * (m - 1)))
        self.lo, self.hi = cols[:3, i_lo], cols[:3, i_hi]
        lo, hi = cols[:, i_lo].tolist(), cols[:, i_hi].tolist()  # as Python floats (the same doubles)
        self.h = (hi[2] - lo[2]) + voxel
        e1, e2 = ((hi[3] - lo[3]) + voxel, (hi[4] - lo[4]) + voxel) if n else (0.0, 0.0)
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
        # The bottom band's top cell: ``bottom_band_cells`` above the robust bottom.
        zb = math.floor(lo[2] / voxel - 0.5 + c.bottom_band_cells + 1e-9)
        self.band_top = zb
        self._cells = cells
        self._bottom: np.ndarray | None = None if self.structure is None else keys[:0]

    def bottom(self) -> np.ndarray:
        """The bottom band (keys): the cells within ``bottom_band_cells`` of the robust bottom, at most
        ``band_top`` high; none for a structure. Computed on first use (a subject in contact)."""
        if self._bottom is None:
            self._bottom = np.compress(self._cells[:, 2] <= self.band_top, self.keys)
        return self._bottom

    def box(self, pad: int) -> Box:
        """The cell box of the object grown by ``pad`` cells (kept: a shape is asked for a few pads only)."""
        b = self._boxes.get(pad)
        if b is None:
            (x0, y0, z0), (x1, y1, z1) = self.cmin, self.cmax
            b = self._boxes[pad] = ((x0 - pad, y0 - pad, z0 - pad), (x1 + pad, y1 + pad, z1 + pad))
        return b


def in_box(
    keys: np.ndarray,
    lo: tuple[int, int, int],
    hi: tuple[int, int, int],
    within: Box,
) -> np.ndarray:
    """The sorted packed ``keys`` whose cells lie in the cell box [lo, hi].

    ``within`` is a cell box known to hold every key (the object's own, ``Shape.cbox``): the query box is
    clipped to it, and an axis it spans whole is not tested. Through the key order (x, then y, then z): the x
    range is one contiguous run of keys (two bisections), and y and z are masks on that run.
    """
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    (a0, b0, c0), (a1, b1, c1) = within
    x0, y0, z0 = max(x0, a0), max(y0, b0), max(z0, c0)
    x1, y1, z1 = min(x1, a1), min(y1, b1), min(z1, c1)
    if x0 > x1 or y0 > y1 or z0 > z1 or not len(keys):
        return keys[:0]
    if x0 > a0 or x1 < a1:
        i0, i1 = keys.searchsorted(((x0 + OFF) << 42, (x1 + OFF + 1) << 42)).tolist()
        keys = keys[i0:i1]
    all_y, all_z = y0 == b0 and y1 == b1, z0 == c0 and z1 == c1
    if all_y and all_z:
        return keys
    if all_z:  # y alone: a range of the keys' low 42 bits (y, then z)
        low = keys & LOW
        return keys[(low >= (y0 + OFF) << 21) & (low <= ((y1 + OFF) << 21 | MASK))]
    z = keys & MASK
    m = (z >= z0 + OFF) & (z <= z1 + OFF)
    if not all_y:
        low = keys & LOW
        m &= (low >= (y0 + OFF) << 21) & (low <= ((y1 + OFF) << 21 | MASK))
    return keys[m]


def columns(keys: np.ndarray) -> Columns:
    """The x, y and z of packed keys as int64 columns, offset by ``OFF`` (distances do not see it)."""
    return keys >> 42, (keys >> 21) & MASK, keys & MASK


def bounds(c: Columns) -> Box:
    """The cell box of non-empty columns of sorted keys (``columns``; x: the first and the last)."""
    x, y, z = c
    return (int(x[0]), int(y.min()), int(z.min())), (int(x[-1]), int(y.max()), int(z.max()))


def near_box(c: Columns, box: Box, other: Box, pad: int) -> tuple[Columns, Box]:
    """The cells ``c`` (columns of sorted keys, whose box is ``box``) within ``pad`` cells of the box
    ``other``, and their box: only the axes along which ``box`` reaches beyond are tested."""
    lo = [v - pad for v in other[0]]
    hi = [v + pad for v in other[1]]
    m = None
    for k in range(3):
        if box[0][k] < lo[k] or box[1][k] > hi[k]:
            mk = (c[k] >= lo[k]) & (c[k] <= hi[k])
            m = mk if m is None else m & mk
    if m is None:
        return c, box
    c = (np.compress(m, c[0]), np.compress(m, c[1]), np.compress(m, c[2]))
    return c, (bounds(c) if len(c[0]) else box)


def has(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Membership of the packed keys ``q`` in the sorted ``keys``."""
    if not len(keys):
        return np.zeros(q.shape, bool)
    return keys.take(keys.searchsorted(q), mode="clip") == q
