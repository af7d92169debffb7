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


def _footprint_share(s: ObjectState, o: ObjectState) -> float:
    lo = np.maximum(s.bbox_min[:2], o.bbox_min[:2])
    hi = np.minimum(s.bbox_max[:2], o.bbox_max[:2])
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    area = float(np.prod(np.clip(s.bbox_max[:2] - s.bbox_min[:2], 1e-9, None)))
    return inter / area


def _volume(s: ObjectState) -> float:
    return float(np.prod(np.clip(s.bbox_max - s.bbox_min, 0.0, None)))


def _inside_share(s: ObjectState, o: ObjectState, volume_s: float | None = None) -> float:
    lo = np.maximum(s.bbox_min, o.bbox_min)
    hi = np.minimum(s.bbox_max, o.bbox_max)
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    return inter / max(_volume(s) if volume_s is None else volume_s, 1e-12)


def _axis_overlap(s: ObjectState, o: ObjectState, axis: int) -> float:
    """Share of ``s``'s extent along ``axis`` that overlaps ``o``'s."""
    lo = max(float(s.bbox_min[axis]), float(o.bbox_min[axis]))
    hi = min(float(s.bbox_max[axis]), float(o.bbox_max[axis]))
    return max(hi - lo, 0.0) / max(float(s.bbox_max[axis] - s.bbox_min[axis]), 1e-9)


_I32 = np.iinfo(np.int32)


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


def _near_box(voxels: np.ndarray, lo: np.ndarray, hi: np.ndarray, voxel: float) -> np.ndarray:
    """Centres ``(v + 0.5) * voxel`` (float64) of the cells whose centre lies in the box [lo, hi], in row order.

    The centre is monotone in the cell index, so the float test per axis is an integer range of cells,
    found once per bound: the same rows as testing every centre, without converting the cells first.
    """
    v = np.asarray(voxels).reshape(-1, 3)
    ok = np.ones(v.shape[0], dtype=bool)
    for i in range(3):
        a, b = float(lo[i]), float(hi[i])
        if math.isnan(a) or math.isnan(b) or a == math.inf or b == -math.inf:
            return np.zeros((0, 3), dtype=np.float64)
        first = _I32.min if a == -math.inf else max(_first_cell(a, voxel), _I32.min)
        last = _I32.max if b == math.inf else min(_last_cell(b, voxel), _I32.max)
        if first > last:
            return np.zeros((0, 3), dtype=np.float64)
        c = v[:, i]
        if first > _I32.min:
            ok &= c >= first
        if last < _I32.max:
            ok &= c <= last
    return (np.compress(ok, v, axis=0).astype(np.float64) + 0.5) * voxel


class RulesPredicateModel:
    """Geometric rules (see the module docstring)."""

    source = "rules"

    def __init__(self, config: RulesPredicateConfig | None = None) -> None:
        self.config = config or RulesPredicateConfig()

    def _closeness(self, gap: float, voxel: float) -> float:
        # Boxes come from voxel cells, so surfaces in contact can overlap by a cell: that is still a gap of 0.
        return float(np.clip(1.0 - max(0.0, abs(gap) - voxel) / self.config.contact_tol_m, 0.0, 1.0))

    def _min_distance(self, s: ObjectState, o: ObjectState, voxel: float) -> float:
        """Smallest distance between the voxel centres of two objects, restricted to their contact zone."""
        reach = self.config.contact_tol_m + 2 * voxel
        # Boxes further apart than the contact reach cannot have voxels in contact: their gap is the answer.
        gap = float(np.max(np.maximum(s.bbox_min - o.bbox_max, o.bbox_min - s.bbox_max)))
        if gap > reach:
            return gap
        ps = _near_box(s.voxels, o.bbox_min - reach, o.bbox_max + reach, voxel)
        po = _near_box(o.voxels, s.bbox_min - reach, s.bbox_max + reach, voxel)
        if ps.shape[0] == 0 or po.shape[0] == 0:
            return float("inf")
        # A regular sub-sample bounds the cost for large contact zones (rows are in a fixed cell order).
        ps = ps[:: max(1, ps.shape[0] // _MAX_CONTACT_POINTS)]
        po = po[:: max(1, po.shape[0] // _MAX_CONTACT_POINTS)]
        d, _ = cKDTree(po).query(ps, k=1)
        return float(np.min(d))

    def _directed(
        self,
        s: ObjectState,
        o: ObjectState,
        voxel: float,
        source: str,
        volumes: tuple[float, float] | None = None,
    ) -> list[Predicate]:
        c = self.config
        vol_s, vol_o = (_volume(s), _volume(o)) if volumes is None else volumes
        out: list[Predicate] = []
        gap_z = float(s.bbox_min[2] - o.bbox_max[2])
        above = float(s.centroid[2]) > float(o.centroid[2])
        fp = _footprint_share(s, o)
        vclose = self._closeness(gap_z, voxel) if above else 0.0
        if vclose > 0 and fp >= c.partial_support_overlap:
            out.append(
                Predicate(
                    s.id, "SUPPORTED_BY", o.id, round(vclose * min(1.0, fp / c.support_overlap), 6), source
                )
            )
            if fp >= c.support_overlap:
                sides = s.bbox_max - s.bbox_min
                upright = float(sides[2]) >= 0.5 * float(max(sides[0], sides[1]))
                out.append(
                    Predicate(
                        s.id, "STANDING_ON" if upright else "LYING_ON", o.id, round(vclose * fp, 6), source
                    )
                )
        inside = _inside_share(s, o, vol_s)
        if inside >= c.inside_fraction and vol_s < 0.5 * vol_o:
            out.append(Predicate(s.id, "INSIDE", o.id, round(inside, 6), source))
        if not out and vol_s < vol_o and float(s.bbox_min[2]) > float(o.bbox_min[2]) + c.contact_tol_m:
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
        for a_id, b_id in ctx.pairs:
            a, b = ctx.object(a_id), ctx.object(b_id)
            if _seq(a_id) > _seq(b_id):
                a, b = b, a
            va, vb = _volume(a), _volume(b)
            directed = self._directed(a, b, ctx.voxel_size, self.source, (va, vb)) + self._directed(
                b, a, ctx.voxel_size, self.source, (vb, va)
            )
            out.extend(directed)
            d = self._min_distance(a, b, ctx.voxel_size)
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
