"""The supports of one frame's pairs in contact, measured together (``service.mapping.predicates.rules``).

Every object of those pairs gets its own region of one key space: its sorted packed keys
(``geometry.pack_raw``'s: x highest) less a common ``kmin`` plus ``i * span`` for the ``i``-th object, where
``span`` holds the x extent of all of them with ``pad`` cells to spare on either side. The shift moves only the
x bits, so each object's keys stay sorted and the concatenation is sorted: a box of one object is one run of the
array (two bisections, for all the boxes at once) with y and z masks, and a cell of object ``s`` moved by a
contact offset (at most ``pad`` cells) is looked up in object ``o`` by adding ``base[o] - base[s]``, for all the
pairs in one bisection. ``rest`` gives, per pair, what the rules' per-pair form computed (the same cells, counts
and sums).

Only the supports are measured this way: their per-pair form made many calls on small arrays (a bottom band's
columns near the other object). The contact test and the CLOSE_BY gap stay per pair (``rules``): measured
together in the same way (tried on 2026-12-22) they were slower, not faster, on the recorded frames (a copy of
every run of cells into the frame's array, per-cell gathers of each pair's bounds, bisections in one large
array instead of each object's own): what they cost is the cells they read, not the calls.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from service.mapping.predicates.cells import LOW, MASK, OFF, Shape, has

_LIMIT = 1 << 21
"""Objects times span (in cells along x) must stay below this: the shifted keys are int64."""


def fits(shapes: Sequence[Shape], pad: int) -> bool:
    """Whether ``shapes`` fit one key space (``FrameKeys``)."""
    x0 = min(s.cmin[0] for s in shapes)
    x1 = max(s.cmax[0] for s in shapes)
    return len(shapes) * (x1 - x0 + 1 + 2 * pad) < _LIMIT


def _ranges(i0: np.ndarray, i1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indices of the runs [i0[p], i1[p]) concatenated, and the run ``p`` of each."""
    n = np.maximum(i1 - i0, 0)
    total = int(n.sum())
    seg = np.repeat(np.arange(len(n), dtype=np.int64), n)
    if not total:
        return seg, seg
    start = np.cumsum(n) - n
    return np.arange(total, dtype=np.int64) + (i0 - start)[seg], seg


class FrameKeys:
    """The keys of a frame's objects in one sorted array (module docstring), and their bottom bands."""

    def __init__(self, shapes: Sequence[Shape], pad: int) -> None:
        """``shapes`` must ``fit``; ``pad``: the largest contact offset a lookup adds, in cells."""
        self.shapes = list(shapes)
        self.index = {id(s): i for i, s in enumerate(self.shapes)}
        x0 = min(s.cmin[0] for s in self.shapes)
        x1 = max(s.cmax[0] for s in self.shapes)
        self.x_rel = x0 - pad
        """x of a shifted key's x bits 0 (its cell's x less this is the bits' value)."""
        self.kmin = (self.x_rel + OFF) << 42
        span = (x1 - x0 + 1 + 2 * pad) << 42
        self.base = np.arange(len(self.shapes), dtype=np.int64) * span
        self.keys = self._table([s.keys for s in self.shapes])

    def _table(self, parts: list[np.ndarray]) -> np.ndarray:
        lens = np.fromiter((len(p) for p in parts), np.int64, len(parts))
        t = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        t -= self.kmin
        t += np.repeat(self.base, lens)
        return t

    def bottom(self, of: np.ndarray) -> np.ndarray:
        """The bottom bands (``Shape.bottom``) of the objects ``of`` in the same key space (none of the
        others)."""
        want = set(of.tolist())
        return self._table([s.bottom() if i in want else s.keys[:0] for i, s in enumerate(self.shapes)])

    def idx(self, shapes: Sequence[Shape]) -> np.ndarray:
        return np.fromiter((self.index[id(s)] for s in shapes), np.int64, len(shapes))

    def _mask(
        self,
        e: np.ndarray,
        seg: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        src: np.ndarray | None,
        axes: tuple[bool, bool] = (True, True),
    ) -> np.ndarray:
        """Which shifted keys ``e`` (``seg``: the box of each) lie in the box [lo, hi]: y and z (those of
        ``axes``), and x too given the object ``src[seg]`` whose region each key is of."""
        m = np.ones(len(e), bool)
        if axes[0]:
            low = e & LOW
            m &= (low >= ((lo[:, 1] + OFF) << 21)[seg]) & (low <= (((hi[:, 1] + OFF) << 21) | MASK)[seg])
        if axes[1]:
            z = e & MASK
            m &= (z >= (lo[:, 2] + OFF)[seg]) & (z <= (hi[:, 2] + OFF)[seg])
        if src is not None:
            xs = (e - self.base[src][seg]) >> 42
            m &= (xs >= (lo[:, 0] - self.x_rel)[seg]) & (xs <= (hi[:, 0] - self.x_rel)[seg])
        return m

    def select(
        self, table: np.ndarray, src: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The keys of ``table`` (``keys`` or ``bottom()``) of object ``src[p]`` within the cell box
        [lo[p], hi[p]] for every ``p``: (the box ``p`` of each, the keys), in the order of ``p`` then key.

        Boxes are clipped to their object's own box first (so that an x run stays in its region)."""
        cmin = np.array([self.shapes[i].cmin for i in src.tolist()], np.int64).reshape(-1, 3)
        cmax = np.array([self.shapes[i].cmax for i in src.tolist()], np.int64).reshape(-1, 3)
        lo, hi = np.maximum(lo, cmin), np.minimum(hi, cmax)
        b = self.base[src] - self.kmin
        i0 = table.searchsorted(b + ((lo[:, 0] + OFF) << 42))
        i1 = table.searchsorted(b + ((hi[:, 0] + 1 + OFF) << 42))
        i1 = np.where((lo <= hi).all(axis=1), i1, i0)
        at, seg = _ranges(i0, i1)
        e = table[at]
        # An axis that every box spans whole (its object's own extent) needs no test.
        cut = (lo[:, 1:] > cmin[:, 1:]) | (hi[:, 1:] < cmax[:, 1:])
        axes = (bool(cut[:, 0].any()), bool(cut[:, 1].any()))
        if not any(axes):
            return seg, e
        m = self._mask(e, seg, lo, hi, None, axes)
        return seg[m], e[m]

    def within(
        self, e: np.ndarray, seg: np.ndarray, src: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray:
        """Which of the shifted keys ``e`` (of object ``src[seg]``) lie in the box [lo[seg], hi[seg]]."""
        return self._mask(e, seg, lo, hi, src)


def rest(
    fk: FrameKeys,
    pairs: Sequence[tuple[Shape, Shape]],
    voxel: float,
    reach: int,
    r: int,
    below: np.ndarray,
) -> list[tuple[float, int, float]]:
    """How each subject ``s`` rests on ``o`` of the (s, o) ``pairs`` (``RulesPredicateModel``'s rest
    measure): the share of the columns of ``s``'s bottom band within ``reach`` cells of ``o``'s box whose lowest
    cell has a cell of ``o`` below it (``below``: the key increments within 45 degrees of down), their count,
    and the mean height of those holding cells."""
    p = len(pairs)
    none = (0.0, 0, math.inf)
    if not p:
        return []
    src, dst = fk.idx([s for s, _ in pairs]), fk.idx([o for _, o in pairs])
    lo = np.array([o.box(reach)[0] for _, o in pairs], np.int64).reshape(-1, 3)
    hi = np.array([o.box(reach)[1] for _, o in pairs], np.int64).reshape(-1, 3)
    seg, e = fk.select(fk.bottom(src), src, lo, hi)
    # The lowest cell of each (x, y) column of each subject's band within the box.
    first = np.ones(len(e), bool)
    first[1:] = ((e[1:] >> 21) != (e[:-1] >> 21)) | (seg[1:] != seg[:-1])
    seg, e = seg[first], e[first]
    n_low = np.bincount(seg, minlength=p)
    lo_r = np.array([o.box(r)[0] for _, o in pairs], np.int64).reshape(-1, 3)
    hi_r = np.array([o.box(r)[1] for _, o in pairs], np.int64).reshape(-1, 3)
    m = fk.within(e, seg, src, lo_r, hi_r)
    seg, e = seg[m], e[m]
    n_near = np.bincount(seg, minlength=p)
    q = e + (fk.base[dst] - fk.base[src])[seg]
    hit = has(fk.keys, below[:, None] + q[None, :]).any(axis=0)
    n_hit = np.bincount(seg[hit], minlength=p)
    z_sum = np.bincount(seg[hit], weights=(e[hit] & MASK), minlength=p)
    out: list[tuple[float, int, float]] = []
    for k in range(p):
        n = int(n_hit[k])
        if not n_low[k] or not n_near[k] or not n:
            out.append(none)
            continue
        # The mean height of the holding cells (an exact integer sum: below 2**53 in float64).
        z = (int(z_sum[k]) - n * OFF) / n
        out.append((n / int(n_low[k]), n, (z - 0.5) * voxel))
    return out
