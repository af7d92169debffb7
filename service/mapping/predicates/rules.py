"""Geometric predicate rules for touching object pairs: the working default (no weights needed).

For a pair, the subject ``s`` and object ``o`` are tried in both orders:

- ``STANDING_ON`` / ``LYING_ON``: ``s`` rests on top of ``o`` (its bottom within the contact tolerance of
  ``o``'s top, its centre higher) with at least ``support_overlap`` of its footprint over ``o``; upright
  (height >= half its longest horizontal side) is standing, flat is lying.
- ``SUPPORTED_BY``: the same vertical contact with at least ``partial_support_overlap`` of the footprint.
- ``INSIDE``: at least ``inside_fraction`` of ``s``'s box lies in ``o``'s box and ``s`` is less than half
  its volume.
- ``ATTACHED_TO``: side contact (a horizontal gap within tolerance, overlapping in the other two axes), not
  resting on ``o``, hanging above ``o``'s bottom, and smaller than ``o``.
- ``TOUCHING`` (symmetric, subject = older object): voxels in contact but none of the above.
- ``CLOSE_BY`` (symmetric): padded boxes intersect but the voxels are not in contact.

Scores in (0, 1] grow with how clearly the condition holds (gap, overlap share); below ``min_score`` a
predicate is not emitted.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from service.mapping.config import RulesPredicateConfig
from service.mapping.predicates.base import PredicateContext
from service.records import ObjectState, Predicate

_MAX_CONTACT_POINTS = 512


def _seq(oid: str) -> int:
    return int(oid.rpartition(":O")[2])


def _volume(s: ObjectState) -> float:
    # np.prod(np.clip(x, 0.0, None)) without the wrappers: the same ufuncs.
    return float(np.multiply.reduce(np.maximum(s.bbox_max - s.bbox_min, 0.0)))


def _axis_overlap(s: ObjectState, o: ObjectState, axis: int) -> float:
    """Share of ``s``'s extent along ``axis`` that overlaps ``o``'s."""
    lo = max(float(s.bbox_min[axis]), float(o.bbox_min[axis]))
    hi = min(float(s.bbox_max[axis]), float(o.bbox_max[axis]))
    return max(hi - lo, 0.0) / max(float(s.bbox_max[axis] - s.bbox_min[axis]), 1e-9)


class _Box:
    """What the rules read of one object, computed once per ``predict`` call (the same numpy operations)."""

    __slots__ = ("area", "bmax", "bmin", "columns", "cz", "state", "upright", "volume", "zmax", "zmin")

    def __init__(self, s: ObjectState) -> None:
        self.state = s
        self.bmin = s.bbox_min
        self.bmax = s.bbox_max
        self.zmin = s.bbox_min[2]
        self.zmax = s.bbox_max[2]
        self.cz = float(s.centroid[2])
        self.volume = _volume(s)
        # The footprint share's denominator and the standing/lying test depend on the subject alone.
        self.area = float(np.multiply.reduce(np.maximum(s.bbox_max[:2] - s.bbox_min[:2], 1e-9)))
        sides = s.bbox_max - s.bbox_min
        self.upright = float(sides[2]) >= 0.5 * float(max(sides[0], sides[1]))
        self.columns = _columns(s)


_I32 = np.iinfo(np.int32)
_I32_MIN, _I32_MAX = int(_I32.min), int(_I32.max)


def _first_cell(bound: float, voxel: float) -> int:
    """The smallest integer c with (c + 0.5) * voxel >= bound (the centre test, exactly as numpy does it)."""
    c = math.floor(bound / voxel - 0.5)
    while (c + 0.5) * voxel >= bound:
        c -= 1
    while (c + 0.5) * voxel < bound:
        c += 1
    return c


def _last_cell(bound: float, voxel: float) -> int:
    """The largest integer c with (c + 0.5) * voxel <= bound."""
    c = math.ceil(bound / voxel - 0.5)
    while (c + 0.5) * voxel <= bound:
        c += 1
    while (c + 0.5) * voxel > bound:
        c -= 1
    return c


def _cell_range(lo: np.ndarray, hi: np.ndarray, voxel: float) -> list[tuple[int, int]] | None:
    """Per axis, the integer cell range [first, last] whose centres ``(c + 0.5) * voxel`` lie in [lo, hi].

    ``None`` when no cell can qualify; a bound at ``_I32_MIN`` / ``_I32_MAX`` means "no test on that side".
    """
    out = []
    los, his = np.asarray(lo).tolist(), np.asarray(hi).tolist()  # the same floats as float(lo[i])
    for i in range(3):
        a, b = los[i], his[i]
        if math.isnan(a) or math.isnan(b) or a == math.inf or b == -math.inf:
            return None
        first = _I32_MIN if a == -math.inf else max(_first_cell(a, voxel), _I32_MIN)
        last = _I32_MAX if b == math.inf else min(_last_cell(b, voxel), _I32_MAX)
        if first > last:
            return None
        out.append((first, last))
    return out


def _cells_near_box(columns: np.ndarray, lo: np.ndarray, hi: np.ndarray, voxel: float) -> np.ndarray:
    """The cells (as a ``(3, K)`` array of columns, row order kept) whose centre lies in the box [lo, hi].

    ``columns`` is the ``(3, M)`` transposed cell array (contiguous rows: the per-axis tests run on
    contiguous memory). The centre is monotone in the cell index, so the float test per axis is an integer
    range of cells, found once per bound: the same cells as testing every centre, without converting them.
    """
    ranges = _cell_range(lo, hi, voxel)
    if ranges is None:
        return np.zeros((3, 0), dtype=columns.dtype)
    ok: np.ndarray | None = None
    for c, (first, last) in zip(columns, ranges, strict=True):
        if first > _I32_MIN:
            t = c >= first
            ok = t if ok is None else ok & t
        if last < _I32_MAX:
            t = c <= last
            ok = t if ok is None else ok & t
    return columns if ok is None else np.compress(ok, columns, axis=1)


def _columns(s: ObjectState) -> np.ndarray:
    """The object's cells as a contiguous ``(3, M)`` array (one row per axis)."""
    return np.ascontiguousarray(np.asarray(s.voxels).reshape(-1, 3).T)


def _centres(columns: np.ndarray, voxel: float) -> np.ndarray:
    """Centres ``(v + 0.5) * voxel`` (float64, one row per cell) of a ``(3, K)`` column array."""
    return (columns.T.astype(np.float64) + 0.5) * voxel


# Cell offsets by squared length k = 0..3 (every offset of squared length <= 3 lies in the 3x3x3 cube).
_CUBE = [(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)]
_SHELLS = tuple(np.array([c for c in _CUBE if sum(v * v for v in c) == k], dtype=np.int64) for k in range(4))
_GRID_MAX_CELLS = 1 << 20


def _grid_min_distance(cs: np.ndarray, co: np.ndarray, voxel: float) -> float | None:
    """Smallest distance between the centres of two ``(3, K)`` cell sets when it is at most sqrt(3) cells.

    Exact: the squared cell distance ``k`` of a pair is an integer, and the float distance of the centres is
    within a relative 2**-20 of ``sqrt(k) * voxel`` (cells are int32), so the pairs of the smallest ``k``
    hold the smallest float distance. Those pairs are found on an occupancy grid of ``co``, shell by shell
    of offsets, and their distance is computed as a nearest-neighbour query computes it
    (``sqrt((dx*dx + dy*dy) + dz*dz)`` of the float64 centres). ``None`` when no pair is that close (or
    the grid would be large): the caller searches otherwise.
    """
    n = cs.shape[1]
    both = np.concatenate((cs, co), axis=1).astype(np.int64)
    lo = both.min(axis=1) - 1
    n0, n1, n2 = (both.max(axis=1) + 2 - lo).tolist()
    if n0 * n1 * n2 > _GRID_MAX_CELLS:
        return None
    strides = np.array([n1 * n2, n2, 1], dtype=np.int64)
    lin = strides @ both - int(strides @ lo)  # the grid is padded by one cell: every shell offset stays in it
    occ = np.zeros(n0 * n1 * n2, dtype=bool)
    occ[lin[n:]] = True
    lin_s = lin[:n, None]
    for shell in _SHELLS:
        hit = occ[lin_s + shell @ strides]
        if hit.any():
            if shell.shape[0] == 1:  # the same cell in both sets: the same centre, a distance of exactly 0
                return 0.0
            rows, offs = np.nonzero(hit)
            a = _centres(cs[:, rows], voxel)
            b = _centres(both[:, rows] + shell[offs].T, voxel)  # the partner cells (exact, same centres)
            d = a - b
            sq = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            return float(np.sqrt(np.min(sq)))
    return None


class RulesPredicateModel:
    """Geometric rules (see the module docstring)."""

    source = "rules"

    def __init__(self, config: RulesPredicateConfig | None = None) -> None:
        self.config = config or RulesPredicateConfig()

    def _closeness(self, gap: float, voxel: float) -> float:
        # Boxes come from voxel cells, so surfaces in contact can overlap by a cell: that is still a gap of 0.
        return float(np.clip(1.0 - max(0.0, abs(gap) - voxel) / self.config.contact_tol_m, 0.0, 1.0))

    def _min_distance(
        self,
        s: ObjectState,
        o: ObjectState,
        voxel: float,
        columns: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> float:
        """Smallest distance between the voxel centres of two objects, restricted to their contact zone.

        ``columns``: the two objects' cells as ``(3, M)`` arrays (:func:`_columns`), when the caller has them.
        """
        reach = self.config.contact_tol_m + 2 * voxel
        # Boxes further apart than the contact reach cannot have voxels in contact: their gap is the answer.
        gap = float(np.max(np.maximum(s.bbox_min - o.bbox_max, o.bbox_min - s.bbox_max)))
        if gap > reach:
            return gap
        cols_s, cols_o = (_columns(s), _columns(o)) if columns is None else columns
        cs = _cells_near_box(cols_s, o.bbox_min - reach, o.bbox_max + reach, voxel)
        co = _cells_near_box(cols_o, s.bbox_min - reach, s.bbox_max + reach, voxel)
        if cs.shape[1] == 0 or co.shape[1] == 0:
            return float("inf")
        # A regular sub-sample bounds the cost for large contact zones (rows are in a fixed cell order).
        cs = cs[:, :: max(1, cs.shape[1] // _MAX_CONTACT_POINTS)]
        co = co[:, :: max(1, co.shape[1] // _MAX_CONTACT_POINTS)]
        d = _grid_min_distance(cs, co, voxel)
        if d is not None:
            return d
        dist, _ = cKDTree(_centres(co, voxel)).query(_centres(cs, voxel), k=1)
        return float(np.min(dist))

    def _directed(self, sb: _Box, ob: _Box, voxel: float, source: str) -> list[Predicate]:
        c = self.config
        s, o = sb.state, ob.state
        vol_s, vol_o = sb.volume, ob.volume
        out: list[Predicate] = []
        gap_z = float(sb.zmin - ob.zmax)
        above = sb.cz > ob.cz
        # The overlap of the two boxes per axis: its first two sides give the footprint, all three the volume
        # (the footprint share over the subject's area, the inside share over its volume).
        sides = np.maximum(np.minimum(sb.bmax, ob.bmax) - np.maximum(sb.bmin, ob.bmin), 0.0)
        x, y, z = sides[0], sides[1], sides[2]
        xy = x * y
        fp = float(xy) / sb.area
        vclose = self._closeness(gap_z, voxel) if above else 0.0
        if vclose > 0 and fp >= c.partial_support_overlap:
            out.append(
                Predicate(
                    s.id, "SUPPORTED_BY", o.id, round(vclose * min(1.0, fp / c.support_overlap), 6), source
                )
            )
            if fp >= c.support_overlap:
                out.append(
                    Predicate(
                        s.id, "STANDING_ON" if sb.upright else "LYING_ON", o.id, round(vclose * fp, 6), source
                    )
                )
        inside = float(xy * z) / max(vol_s, 1e-12)
        if inside >= c.inside_fraction and vol_s < 0.5 * vol_o:
            out.append(Predicate(s.id, "INSIDE", o.id, round(inside, 6), source))
        if not out and vol_s < vol_o and float(sb.zmin) > float(ob.bmin[2]) + c.contact_tol_m:
            best = 0.0
            for axis, other in ((0, 1), (1, 0)):
                gap = max(
                    float(s.bbox_min[axis] - o.bbox_max[axis]), float(o.bbox_min[axis] - s.bbox_max[axis])
                )
                if gap > -2 * voxel:  # side by side along this axis, not interpenetrating
                    share = min(_axis_overlap(s, o, other), _axis_overlap(s, o, 2))
                    best = max(best, self._closeness(gap, voxel) * share)
            if best > 0:
                out.append(Predicate(s.id, "ATTACHED_TO", o.id, round(best, 6), source))
        return [p for p in out if p.score >= c.min_score]

    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """Predicates for every pair of ``ctx`` (both directions), sorted by (subject, predicate, object)."""
        out: list[Predicate] = []
        boxes: dict[str, _Box] = {}  # per object of this call, computed once
        for a_id, b_id in ctx.pairs:
            if _seq(a_id) > _seq(b_id):
                a_id, b_id = b_id, a_id
            for oid in (a_id, b_id):
                if oid not in boxes:
                    boxes[oid] = _Box(ctx.object(oid))
            ab, bb = boxes[a_id], boxes[b_id]
            a, b = ab.state, bb.state
            directed = self._directed(ab, bb, ctx.voxel_size, self.source) + self._directed(
                bb, ab, ctx.voxel_size, self.source
            )
            out.extend(directed)
            d = self._min_distance(a, b, ctx.voxel_size, (ab.columns, bb.columns))
            contact = self.config.contact_tol_m + ctx.voxel_size
            if d <= contact:
                if not directed:
                    score = round(float(np.clip(1.0 - d / (2 * contact), 0.0, 1.0)), 6)
                    if score >= self.config.min_score:
                        out.append(Predicate(a.id, "TOUCHING", b.id, score, self.source))
            else:
                score = round(float(np.clip(contact / d, 0.0, 1.0)), 6)
                if score >= self.config.min_score:
                    out.append(Predicate(a.id, "CLOSE_BY", b.id, score, self.source))
        return tuple(sorted(out, key=lambda p: (p.subject, p.predicate, p.object)))
