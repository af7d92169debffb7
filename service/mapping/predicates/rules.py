"""Geometric predicate rules: one predicate per candidate pair, from voxels, relative to the map's up axis.

The rules reproduce the semantics the generated scenes are labelled with (``service.sources.sim``: contacts
of the settled physics, support normals, containers, pictures on walls), measured on what a map has: the
objects' voxel centres, rotated into the *up frame* (``z`` along the up axis, ``PredicateContext.up``).
Every extent below is robust: the 2nd to 98th percentile of an even sample of 512 voxel centres (all of
them under 100 voxels) plus one voxel, so that a few noisy voxels do not move a surface.

Shape of one object:

- *structure*: a floor (both horizontal extents >= ``structure_min_m``, height <= ``structure_thin_m``) or a
  wall (height and longest horizontal extent >= ``structure_min_m``, the other horizontal extent <=
  ``structure_thin_m``). Two structures never relate (the floor meets the walls by construction).
- *fixture*: a structure or an object at least ``fixture_height_m`` tall (furniture, pictures): two
  fixtures in contact are not TOUCHING (furniture against a wall is not a relation users ask for).
- *flat*: height < ``flat_ratio`` x its longest horizontal extent (oriented by a PCA of the footprint).

Contact: cells of the pair nearer than ``contact_cells`` voxels (face and edge neighbours, not a one-cell
gap), on the objects' cells in the up frame (the map's own cells when up is +z; re-voxelized along the up
axis otherwise). A contact is *vertical from below* when the subject's cell lies above the other's within
45 degrees of up (``dz >= |d| cos 45``), as the ground truth's support normal. The bottom band of a subject
is its cells within ``bottom_band_cells`` of its robust bottom; a *column* of it is one (x, y) of the band,
and the column's lowest cell is what rests on a support (a table's legs, a shelf's sides rest as fully as a
flat bottom; an inflated neighbour beside the subject lies beside those cells, not under them).

Cost: every test is a lookup of packed cell keys (``geometry.pack_raw``) in the other object's sorted keys,
restricted first by boxes (one run of keys per x column of a box), so a pair costs what its contact zone
holds, not what its objects hold; a CLOSE_BY gap is a brute-force (or k-d tree) distance over the cells of
each side within reach of the other, on at most 1,024 of them. Shapes are computed once per ``predict``
(every object of a candidate pair was observed in that frame, so a cache across frames would not hit).

For a pair, in this order (the first that holds gives the pair's single predicate):

1. ``ATTACHED_TO``: the subject touches a wall, hangs (its bottom >= ``hang_m`` above the wall's bottom)
   and is thin along the wall's normal (<= ``plate_m``).
2. ``STANDING_ON`` / ``LYING_ON`` / ``INSIDE`` (support): a share ``f`` of the columns of the subject's
   bottom band (near the other object) rests on it: a vertical contact from below of the column's lowest
   cell (``f >= min_support``), and the subject's centre is a voxel above the cells that hold it. When
   both directions qualify the larger share wins. The supported subject is ``INSIDE`` when the support
   is a container: height <= ``container_max_h_m``, flat, with a rim rising ``rim_cells`` voxels above
   the subject's bottom, and the subject's centre over the container's footprint; else ``LYING_ON`` if
   the subject is flat, ``STANDING_ON`` if not.
3. ``TOUCHING`` (symmetric, subject = the older object): in contact, not two fixtures.
4. ``CLOSE_BY`` (symmetric): no contact, neither a structure, the surface gap (the centres' distance less
   one voxel) below ``close_by_m`` (the generator's 0.2 m).

Contradictions cannot arise: one predicate per unordered pair, so A on B excludes B on A, and STANDING_ON
excludes LYING_ON. Scores in (0, 1] are calibrated to be read as confidence: contact scores fall linearly
from 1 at a one-voxel distance to 0 at two voxels; support scores are the contact score times
``min(1, f / support_full)``; CLOSE_BY is a logistic in the gap centred at ``close_by_m`` with a 2 cm scale.
A predicate scored below ``min_score`` is not emitted.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from service.mapping.config import RulesPredicateConfig
from service.mapping.geometry import pack_raw, unpack
from service.mapping.predicates.base import PredicateContext
from service.records import ObjectState, Predicate

_SAMPLE = 512
"""Cells an object's extents, centre and footprint axis are measured on (an even sample above it)."""
_MAX_ZONE = 1024
"""Cells of each side a CLOSE_BY distance is measured on (an even sample above it)."""
_KX, _KY = 1 << 42, 1 << 21
"""Key increments of one cell along x and y (``geometry.pack_raw``: 21 bits per axis, z lowest)."""
_OFF, _MASK = 1 << 20, (1 << 21) - 1


def _seq(oid: str) -> int:
    return int(oid.rpartition(":O")[2])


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


def _offsets(cells: float) -> tuple[np.ndarray, np.ndarray]:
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


def _delta(off: np.ndarray) -> np.ndarray:
    """Packed-key increments of cell offsets."""
    return off[:, 0] * _KX + off[:, 1] * _KY + off[:, 2]


def _sample(cells: np.ndarray, n: int) -> np.ndarray:
    """An even sample of ``n`` rows (all below ``n``): every 7919th modulo the count, which does not alias with
    the layers of key-sorted cells as a plain stride does."""
    if len(cells) <= n:
        return cells
    return cells[(np.arange(n, dtype=np.int64) * 7919) % len(cells)]


class _Shape:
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

    def __init__(self, s: ObjectState, voxel: float, rot: np.ndarray | None, c: RulesPredicateConfig):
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
        pts = (_sample(cells, _SAMPLE) + 0.5) * voxel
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


def _in_box(keys: np.ndarray, lo: tuple[int, int, int], hi: tuple[int, int, int]) -> np.ndarray:
    """The sorted packed ``keys`` whose cells lie in the cell box [lo, hi].

    Through the key order (x, then y, then z): one contiguous run of keys per x column of the box, so the cost
    follows the box, not the object.
    """
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    if x0 > x1 or y0 > y1 or z0 > z1 or not len(keys):
        return keys[:0]
    xs = np.arange(x0 + _OFF, x1 + _OFF + 1, dtype=np.int64) << 42
    i0 = keys.searchsorted(xs + (((y0 + _OFF) << 21) | (z0 + _OFF)))
    i1 = keys.searchsorted(xs + (((y1 + _OFF) << 21) | (z1 + _OFF)), side="right")
    n = i1 - i0
    if len(n) == 1:
        k = keys[int(i0[0]) : int(i1[0])]
    else:
        total = int(n.sum())
        if not total:
            return keys[:0]
        k = keys[np.repeat(i0 - (np.cumsum(n) - n), n) + np.arange(total, dtype=np.int64)]
    z = k & _MASK
    return np.compress((z >= z0 + _OFF) & (z <= z1 + _OFF), k)


def _clip(
    box: tuple[tuple[int, int, int], tuple[int, int, int]], sh: _Shape
) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """``box`` intersected with the cell box of ``sh``."""
    lo = tuple(max(a, b) for a, b in zip(box[0], sh.cmin, strict=True))
    hi = tuple(min(a, b) for a, b in zip(box[1], sh.cmax, strict=True))
    return lo, hi  # type: ignore[return-value]


def _near(c: np.ndarray, other: np.ndarray, pad: int) -> np.ndarray:
    """Which of the cells ``c`` lie within ``pad`` cells of the box of the cells ``other``."""
    lo = [int(other[:, k].min()) - pad for k in range(3)]
    hi = [int(other[:, k].max()) + pad for k in range(3)]
    m = (c[:, 0] >= lo[0]) & (c[:, 0] <= hi[0])
    m &= (c[:, 1] >= lo[1]) & (c[:, 1] <= hi[1])
    m &= (c[:, 2] >= lo[2]) & (c[:, 2] <= hi[2])
    return m


def _has(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Membership of the packed keys ``q`` in the sorted ``keys``."""
    if not len(keys):
        return np.zeros(q.shape, bool)
    i = keys.searchsorted(q)
    np.minimum(i, len(keys) - 1, out=i)
    return keys[i] == q


class _Contact:
    """Contact measurements of one pair (a, b): distance, and the supports by direction."""

    __slots__ = ("a_on_b", "b_on_a", "d", "n_a", "n_b", "za_sup", "zb_sup")

    def __init__(
        self,
        d: float,
        a_on_b: float = 0.0,
        b_on_a: float = 0.0,
        za_sup: float = math.inf,
        zb_sup: float = math.inf,
        n_a: int = 0,
        n_b: int = 0,
    ) -> None:
        self.d = d
        """Smallest distance between the two objects' cell centres (metres; the box gap beyond reach)."""
        self.a_on_b, self.b_on_a = a_on_b, b_on_a
        """Share of a's bottom band resting on b (vertical contacts from below), and the converse."""
        self.za_sup, self.zb_sup = za_sup, zb_sup
        """Mean height of the support cells under a (under b)."""
        self.n_a, self.n_b = n_a, n_b
        """Columns of a resting on b, and the converse."""


class RulesPredicateModel:
    """Geometric rules (see the module docstring)."""

    source = "rules"

    def __init__(self, config: RulesPredicateConfig | None = None) -> None:
        self.config = config or RulesPredicateConfig()
        off, n = _offsets(self.config.contact_cells)
        # Contact offsets grouped by length (the same cell, faces, edges, ...): the first group that hits is
        # the pair's distance.
        self._contact_groups = [
            (float(length), _delta(off[np.isclose(n, length)])) for length in np.unique(np.round(n, 9))
        ]
        below = (off[:, 2] < 0) & (-off[:, 2] >= math.cos(math.radians(45.0)) * n - 1e-9)
        self._below_delta = _delta(off[below])
        self._r = math.floor(self.config.contact_cells + 1e-9)

    # ------------------------------------------------------------------ measurements

    def _rest(self, s: _Shape, o: _Shape, voxel: float, reach: int) -> tuple[float, int, float]:
        """How ``s`` rests on ``o``: the share of the columns of ``s``'s bottom band (near ``o``) whose lowest
        cell has a cell of ``o`` below it within 45 degrees of up, their count, and the mean height of those
        holding cells of ``o``.

        Per column, so that a sparse underside (a table's legs, a shelf's sides) counts as fully as a flat
        one, and an inflated neighbour beside ``s`` (whose cells lie beside the lowest ones, not under them)
        does not count at all.
        """
        lo, hi = o.box(reach)
        inside = all(a >= b for a, b in zip(s.cmin, lo, strict=True)) and all(
            a <= b for a, b in zip(s.cmax, hi, strict=True)
        )
        band = s.bottom if inside else _in_box(s.bottom, *_clip((lo, hi), s))
        if not len(band):
            return 0.0, 0, math.inf
        col = band >> 21
        first = np.ones(len(band), bool)
        first[1:] = col[1:] != col[:-1]
        lowest = np.compress(first, band)
        near = _in_box(lowest, *_clip(o.box(self._r), s))
        if not len(near):
            return 0.0, 0, math.inf
        h = _has(o.keys, near[:, None] + self._below_delta[None, :])
        hit = h[:, 0].copy()
        for k in range(1, h.shape[1]):
            hit |= h[:, k]
        n = int(np.count_nonzero(hit))
        if not n:
            return 0.0, 0, math.inf
        z = (np.compress(hit, near) & _MASK) - _OFF
        return n / len(lowest), n, (float(z.mean()) - 0.5) * voxel

    def _distance(self, a: _Shape, b: _Shape, voxel: float, reach: int) -> float:
        """Smallest distance between the cell centres of ``a`` and ``b`` within ``reach`` cells of each other's
        box (metres; ``reach`` + 1 cells when none)."""
        far = (reach + 1) * voxel
        ka = _in_box(a.keys, *_clip(b.box(reach), a))
        kb = _in_box(b.keys, *_clip(a.box(reach), b))
        if not len(ka) or not len(kb):
            return far
        za, zb = unpack(ka).astype(np.int64), unpack(kb).astype(np.int64)
        # Each side only where the other one is.
        za = za[_near(za, zb, reach)]
        zb = zb[_near(zb, za, reach)] if len(za) else zb[:0]
        if not len(za) or not len(zb):
            return far
        za, zb = _sample(za, _MAX_ZONE), _sample(zb, _MAX_ZONE)
        if len(za) * len(zb) <= 1 << 15:
            d2 = sum((za[:, k, None] - zb[None, :, k]) ** 2 for k in range(3))
            return min(math.sqrt(float(np.min(d2))) * voxel, far)
        d, _ = cKDTree(zb).query(za, k=1, distance_upper_bound=reach + 1)
        return min(float(np.min(d)) * voxel, far)

    def _touch(self, a: _Shape, b: _Shape) -> float:
        """The smallest contact offset (cells) between ``a`` and ``b``, ``inf`` beyond contact: the cells of the
        smaller object near the larger one's box, looked up in the larger one's keys by growing offsets."""
        s, o = (a, b) if len(a.keys) <= len(b.keys) else (b, a)
        q = _in_box(s.keys, *_clip(o.box(self._r), s))
        if not len(q):
            return math.inf
        for length, delta in self._contact_groups:
            if _has(o.keys, q[:, None] + delta[None, :]).any():
                return length
        return math.inf

    def _contact(self, a: _Shape, b: _Shape, voxel: float) -> _Contact:
        c = self.config
        gap_c = max(x - y for p, q in ((a, b), (b, a)) for x, y in zip(p.cmin, q.cmax, strict=True))
        gap = float(gap_c) * voxel
        reach = c.close_by_m + 2 * voxel
        if gap > reach:
            return _Contact(gap)
        d = self._touch(a, b) * voxel
        reach_c = math.ceil(reach / voxel - 1e-9)
        if d > c.contact_cells * voxel:
            if a.structure is not None or b.structure is not None:
                return _Contact(max(gap, reach))  # no CLOSE_BY with a floor or a wall: not measured
            return _Contact(self._distance(a, b, voxel, reach_c))
        # A subject rests on the other only with its centre above the other's lowest cell and one voxel more.
        none = (0.0, 0, math.inf)
        fa, na, za_sup = self._rest(a, b, voxel, reach_c) if a.centre[2] > (b.cmin[2] + 1.5) * voxel else none
        fb, nb, zb_sup = self._rest(b, a, voxel, reach_c) if b.centre[2] > (a.cmin[2] + 1.5) * voxel else none
        return _Contact(d, fa, fb, za_sup, zb_sup, na, nb)

    def _contact_score(self, d: float, voxel: float) -> float:
        return float(np.clip(2.0 - d / voxel, 0.0, 1.0))

    # ------------------------------------------------------------------ rules

    def _attached(self, s: _Shape, o: _Shape, ct: _Contact, voxel: float) -> float:
        c = self.config
        if o.structure != "wall" or s.structure is not None or ct.d > c.contact_cells * voxel:
            return 0.0
        if s.lo[2] < o.lo[2] + c.hang_m:
            return 0.0
        normal = np.array([-o.axis[1], o.axis[0]])
        xy = s.sample[:, :2] @ normal
        thick = float(np.subtract(*np.percentile(xy, [98.0, 2.0]))) + voxel if len(xy) else 0.0
        if thick > c.plate_m:
            return 0.0
        return self._contact_score(ct.d, voxel)

    def _container(self, o: _Shape, s: _Shape, voxel: float) -> bool:
        c = self.config
        if not (o.h <= c.container_max_h_m and o.flat):
            return False
        if o.hi[2] < s.lo[2] + c.rim_cells * voxel:
            return False
        return bool(np.all(s.centre[:2] >= o.lo[:2]) and np.all(s.centre[:2] <= o.hi[:2]))

    def _pair(self, a: _Shape, b: _Shape, voxel: float) -> Predicate | None:
        c = self.config
        if a.structure is not None and b.structure is not None:
            return None
        ct = self._contact(a, b, voxel)
        src = self.source
        # 1. pictures on walls
        for s, o in ((a, b), (b, a)):
            sc = self._attached(s, o, ct, voxel)
            if sc > 0:
                return Predicate(s.state.id, "ATTACHED_TO", o.state.id, round(sc, 6), src)
        contact = ct.d <= c.contact_cells * voxel
        if contact:
            cs = self._contact_score(ct.d, voxel)
            # 2. support (the larger share of the two directions)
            options = []
            # The subject's centre is above the points that hold it (the generator's "centre above contact").
            if ct.a_on_b >= c.min_support and a.centre[2] > ct.za_sup + voxel:
                options.append((ct.a_on_b, a, b))
            if ct.b_on_a >= c.min_support and b.centre[2] > ct.zb_sup + voxel:
                options.append((ct.b_on_a, b, a))
            if options:
                f, s, o = max(options, key=lambda t: t[0])
                score = round(cs * min(1.0, f / c.support_full), 6)
                if self._container(o, s, voxel):
                    name = "INSIDE"
                elif s.flat:
                    name = "LYING_ON"
                else:
                    name = "STANDING_ON"
                return Predicate(s.state.id, name, o.state.id, score, src)
            # 4. contact without support
            if a.fixture and b.fixture:
                return None
            return Predicate(a.state.id, "TOUCHING", b.state.id, round(cs, 6), src)
        # 5. near without contact
        if a.structure is not None or b.structure is not None:
            return None
        gap = ct.d - voxel
        z = (gap - c.close_by_m) / 0.02
        score = 1.0 / (1.0 + math.exp(min(z, 50.0)))
        return Predicate(a.state.id, "CLOSE_BY", b.state.id, round(score, 6), src)

    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """One predicate (or none) per pair of ``ctx``, sorted by (subject, predicate, object)."""
        rot = up_rotation(ctx.up)
        shapes: dict[str, _Shape] = {}
        out: list[Predicate] = []
        for a_id, b_id in ctx.pairs:
            if _seq(a_id) > _seq(b_id):
                a_id, b_id = b_id, a_id
            for oid in (a_id, b_id):
                if oid not in shapes:
                    shapes[oid] = _Shape(ctx.object(oid), ctx.voxel_size, rot, self.config)
            p = self._pair(shapes[a_id], shapes[b_id], ctx.voxel_size)
            if p is not None and p.score >= self.config.min_score:
                out.append(p)
        return tuple(sorted(out, key=lambda p: (p.subject, p.predicate, p.object)))
