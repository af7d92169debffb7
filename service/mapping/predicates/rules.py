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

Cost: every test is a lookup of packed cell keys (``geometry.pack_raw``; the mapper hands over the keys it
holds, ``PredicateContext.keys``) in the other object's sorted keys, restricted first by boxes (one run of
keys for the box's x range, masks for y and z where the box cuts the object), so a pair costs what its
contact zone holds, not what its objects hold; a CLOSE_BY gap is the exact smallest distance between the
cells of each side within reach of the other (on at most 1,024 of them), over the cells that can be nearest
(no farther from the other's box than a pair near both boxes). Shapes are computed once per ``predict``
(every object of a candidate pair was observed in that frame, so a cache across frames would not hit), their
bottom band on first use. The supports of all the frame's pairs in contact are measured together, in one key
space for their objects (``frame``); the contact test and the gap pair by pair (what they cost is the cells
they read, not numpy's per-call overhead).

For a pair, in this order (the first that holds gives the pair's single predicate):

1. ``ATTACHED_TO``: the subject touches a wall, hangs (its bottom >= ``hang_m`` above the wall's bottom)
   and is thin along the wall's normal (<= ``plate_m``).
2. ``STANDING_ON`` / ``LYING_ON`` / ``INSIDE`` (support): a share ``f`` of the columns of the subject's
   bottom band (near the other object) rests on it: a vertical contact from below of the column's lowest
   cell (``f >= min_support``, or at least ``min_support_columns`` such columns: a shelf rests on its sides
   under a raised bottom board), and the subject's centre is above the contact (half a voxel above the
   cells that hold it). When both directions qualify the larger share wins. A structure rests on nothing.
   *One support per subject*: the one most of its columns rest on (then the larger share, the higher
   support); through a thin object (a cube on a block on a shelf, a ball in a tray on a table) the lower
   one, which the support rests on, also meets the subject, and the subject is CLOSE_BY it instead (nothing
   with a floor or a wall). Any other object it rests on less is a neighbour on the same support whose cells
   lie under the subject's where the two interpenetrate (objects pushed together in a noisy map): a contact
   without support (3.).
   The supported subject is ``INSIDE`` when the support is a container: not a structure nor a fixture,
   height <= ``container_max_h_m``, flat, with a rim rising ``rim_cells`` voxels above the subject's
   bottom, and the subject's centre over the container's footprint; else ``LYING_ON`` if the subject is
   flat, ``STANDING_ON`` if not.
3. Contact without support: with a structure, ``TOUCHING`` (an object against a wall; nothing for a fixture
   against a wall, or on a floor it does not stand on). With a fixture, ``CLOSE_BY``: the generator places
   furniture apart and never lets it touch, so furniture meeting something in a map is near it. Between two
   objects, ``TOUCHING`` when they interpenetrate as much as objects pushed together do in a noisy map
   (``touch_share`` of the smaller one's cells are the other's too, a logistic around it), or meet face to
   face without sharing a cell (a clean map); ``CLOSE_BY`` otherwise (noise and pose jitter inflate objects
   by a few centimetres, so objects a few centimetres apart meet).
4. ``CLOSE_BY`` (symmetric): no contact, neither a structure, the surface gap (the centres' distance less
   one voxel) below ``close_by_m`` (the generator's 0.2 m).

``TOUCHING`` and ``CLOSE_BY`` are symmetric (subject = the older object). Contradictions cannot arise: one
predicate per unordered pair, so A on B excludes B on A, and STANDING_ON excludes LYING_ON.

Scores in (0, 1) read as confidence, the rule's reliability (``_RELIABILITY``: the share of its predictions
that were right on the development scenes) times its own measure: supports by how much of the bottom band
rests (``support_full``) and the contact distance, TOUCHING against CLOSE_BY by the logistic, CLOSE_BY by a
logistic in the gap centred at ``close_by_m`` with a 2 cm scale. Reliable relations (pictures on walls,
furniture on the floor) rank first, which is what recall at k counts. A predicate scored below
``min_score`` is not emitted.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from service.mapping.config import RulesPredicateConfig
from service.mapping.predicates import frame
from service.mapping.predicates.base import PredicateContext
from service.mapping.predicates.cells import (
    MAX_ZONE,
    Shape,
    bounds,
    columns,
    has,
    in_box,
    key_delta,
    near_box,
    offsets,
    sample,
    up_rotation,
)
from service.records import Predicate

__all__ = ["RulesPredicateModel", "up_rotation"]

_RELIABILITY: dict[str, float] = {
    "ATTACHED_TO": 0.95,
    "FURNITURE_ON_FLOOR": 0.95,
    "INSIDE": 0.8,
    "LYING_ON": 0.7,
    "STANDING_ON": 0.8,
    "TOUCHING_OBJECTS": 0.6,
    "CLOSE_BY_OBJECTS": 0.6,
    "TOUCHING_STRUCTURE": 0.4,
    "CLOSE_BY_CONTACT": 0.5,
    "CLOSE_BY": 0.6,
}
"""The share of each rule's predictions that is right (a score is this times the rule's own confidence)."""


def _box_d2(p: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Squared distance of each point of ``p`` to the box of the points ``other`` (both (n, 3), non-empty)."""
    g = np.maximum(other.min(axis=0) - p, 0.0) + np.maximum(p - other.max(axis=0), 0.0)
    return np.einsum("ij,ij->i", g, g)


def _box_gap(a: Shape, b: Shape) -> float:
    """The gap between the two objects' cell boxes along the axis that separates them most, in cells."""
    (ax0, ay0, az0), (ax1, ay1, az1) = a.cbox
    (bx0, by0, bz0), (bx1, by1, bz1) = b.cbox
    return float(max(ax0 - bx1, ay0 - by1, az0 - bz1, bx0 - ax1, by0 - ay1, bz0 - az1))


def _seq(oid: str) -> int:
    return int(oid.rpartition(":O")[2])


_Rule = tuple[str, str, str, float, str]
"""(subject, predicate, object, the rule's own measure in (0, 1], the rule's key in ``_RELIABILITY``)."""


class _Support:
    """``s`` rests on ``o``: the share ``f`` and count ``n`` of its bottom band's columns that do, at height
    ``z`` (the mean of the holding cells)."""

    __slots__ = ("f", "n", "o", "s", "z")

    def __init__(self, s: Shape, o: Shape, f: float, n: int, z: float) -> None:
        self.s, self.o, self.f, self.n, self.z = s, o, f, n, z


class _Contact:
    """Contact measurements of one pair (a, b): distance, and the supports by direction."""

    __slots__ = ("a_on_b", "b_on_a", "d", "n_a", "n_b", "shared", "za_sup", "zb_sup")

    def __init__(
        self,
        d: float,
        a_on_b: float = 0.0,
        b_on_a: float = 0.0,
        za_sup: float = math.inf,
        zb_sup: float = math.inf,
        n_a: int = 0,
        n_b: int = 0,
        shared: float = 0.0,
    ) -> None:
        self.d = d
        """Smallest distance between the two objects' cell centres (metres; the box gap beyond reach)."""
        self.a_on_b, self.b_on_a = a_on_b, b_on_a
        """Share of a's bottom band resting on b (vertical contacts from below), and the converse."""
        self.za_sup, self.zb_sup = za_sup, zb_sup
        """Mean height of the support cells under a (under b)."""
        self.n_a, self.n_b = n_a, n_b
        """Columns of a resting on b, and the converse."""
        self.shared = shared
        """Share of the smaller object's cells the other one holds too."""


class RulesPredicateModel:
    """Geometric rules (see the module docstring)."""

    source = "rules"

    def __init__(self, config: RulesPredicateConfig | None = None) -> None:
        self.config = config or RulesPredicateConfig()
        off, n = offsets(self.config.contact_cells)
        # Contact offsets but the origin, by length: the first column of a lookup that hits is the distance.
        self._neighbour_delta, self._neighbour_len = key_delta(off[1:]), n[1:]
        below = (off[:, 2] < 0) & (-off[:, 2] >= math.cos(math.radians(45.0)) * n - 1e-9)
        self._below_delta = key_delta(off[below])
        self._r = math.floor(self.config.contact_cells + 1e-9)

    # ------------------------------------------------------------------ measurements

    def _distance(self, a: Shape, b: Shape, voxel: float, reach: int) -> float:
        """Smallest distance between the cell centres of ``a`` and ``b`` within ``reach`` cells of each other's
        box (metres; ``reach`` + 1 cells when none)."""
        far = (reach + 1) * voxel
        ka = in_box(a.keys, *b.box(reach), a.cbox)
        kb = in_box(b.keys, *a.box(reach), b.cbox)
        if not len(ka) or not len(kb):
            return far
        ca, cb = columns(ka), columns(kb)
        if len(ka) > MAX_ZONE or len(kb) > MAX_ZONE:
            # Each side only where the other one is, before the sample.
            box_b = bounds(cb)
            ca, box_a = near_box(ca, bounds(ca), box_b, reach)
            if not len(ca[0]):
                return far
            cb, _ = near_box(cb, box_b, box_a, reach)
            if not len(cb[0]):
                return far
        # (Without a sample that filter changes nothing: a cell beyond ``reach`` cells of the other's box along
        # an axis is at least ``reach`` + 1 from all of it, and the distance is capped there.)
        za = sample(np.column_stack(ca), MAX_ZONE).astype(np.float64)
        zb = sample(np.column_stack(cb), MAX_ZONE).astype(np.float64)
        if len(za) * len(zb) > 1 << 15:
            # (Below that one distance matrix is cheaper than the pruning.) Only cells that can be the nearest: no
            # farther from the other's box than the nearest pair among the 32 cells of each side nearest the other's
            # box (exact: the minimum over all pairs is kept).
            da, db = _box_d2(za, zb), _box_d2(zb, za)
            if float(da.min()) >= (reach + 1) ** 2:
                return far
            fa = np.argpartition(da, 31)[:32] if len(da) > 32 else slice(None)
            fb = np.argpartition(db, 31)[:32] if len(db) > 32 else slice(None)
            u2 = float(cdist(za[fa], zb[fb], "sqeuclidean").min())
            za = za[da <= u2]
            zb = zb[_box_d2(zb, za) <= u2]
        if len(za) * len(zb) <= 1 << 15:
            # Squared distances of integer cells are exact in float64, as is their square root's rounding.
            d2 = float(cdist(za, zb, "sqeuclidean").min())
            return min(math.sqrt(d2) * voxel, far)
        d, _ = cKDTree(zb).query(za, k=1, distance_upper_bound=reach + 1)
        return min(float(np.min(d)) * voxel, far)

    def _contacts(self, pairs: list[tuple[Shape, Shape]], voxel: float) -> list[_Contact]:
        """The contact measurements of each pair (a, b): the contact and the gap pair by pair, the supports of
        all the pairs in contact together (``frame.rest``)."""
        c = self.config
        reach = c.close_by_m + 2 * voxel
        reach_c = math.ceil(reach / voxel - 1e-9)
        out: list[_Contact] = []
        rests: list[tuple[Shape, Shape]] = []
        touching: list[tuple[int, float, float]] = []
        for k, (a, b) in enumerate(pairs):
            gap = _box_gap(a, b) * voxel
            if gap > reach:
                out.append(_Contact(gap))
                continue
            d, shared = self._touch(a, b)
            d *= voxel
            if d > c.contact_cells * voxel:
                if a.structure is not None or b.structure is not None:
                    out.append(_Contact(max(gap, reach)))  # no CLOSE_BY with a floor or a wall: not measured
                else:
                    out.append(_Contact(self._distance(a, b, voxel, reach_c)))
                continue
            out.append(_Contact(d))  # replaced below, with its supports
            touching.append((k, d, shared))
            # A subject rests on the other only with its centre above the other's lowest cell and one voxel
            # more.
            for s, o in ((a, b), (b, a)):
                if s.centre[2] > (o.cmin[2] + 1.0) * voxel:
                    rests.append((s, o))
        rested = iter(self._rests(rests, voxel, reach_c))
        none = (0.0, 0, math.inf)
        for k, d, shared in touching:
            a, b = pairs[k]
            fa, na, za = next(rested) if a.centre[2] > (b.cmin[2] + 1.0) * voxel else none
            fb, nb, zb = next(rested) if b.centre[2] > (a.cmin[2] + 1.0) * voxel else none
            out[k] = _Contact(d, fa, fb, za, zb, na, nb, shared)
        return out

    def _rests(
        self, rests: list[tuple[Shape, Shape]], voxel: float, reach: int
    ) -> list[tuple[float, int, float]]:
        """How each subject rests on the other of the (subject, other) ``rests``: in one key space for all
        their objects when they fit it, else one per pair."""
        if not rests:
            return []
        shapes = list({id(x): x for sp in rests for x in sp}.values())
        groups = [rests] if frame.fits(shapes, self._r) else [[sp] for sp in rests]
        out: list[tuple[float, int, float]] = []
        for g in groups:
            fk = frame.FrameKeys(list({id(x): x for sp in g for x in sp}.values()), self._r)
            out += frame.rest(fk, g, voxel, reach, self._r, self._below_delta)
        return out

    def _touch(self, a: Shape, b: Shape) -> tuple[float, float]:
        """The smallest contact offset (cells) between ``a`` and ``b`` (``inf`` beyond contact), and how much
        they meet: the share of the smaller object's cells that the other one holds too (objects pushed
        together interpenetrate in a noisy map), or, when they share none, the share that has a neighbour of
        the other one (a clean contact). On the cells of the smaller object near the larger one's box, looked
        up in the larger one's keys (the offsets of a large contact zone from whichever side has fewer cells
        near the other: the same cells meet)."""
        s, o = (a, b) if len(a.keys) <= len(b.keys) else (b, a)
        q = in_box(s.keys, *o.box(self._r), s.cbox)
        if not len(q):
            return math.inf, 0.0
        shared = int(np.count_nonzero(has(o.keys, q)))
        if shared:
            return 0.0, shared / len(s.keys)
        # Every cell of ``o`` that touches ``q`` lies within ``r`` of ``s``'s box: for a large ``q`` the offsets'
        # lookups go from the side with fewer cells there.
        ko = in_box(o.keys, *s.box(self._r), o.cbox) if len(q) > 64 else o.keys
        if len(ko) < len(q):
            t = ko[None, :] - self._neighbour_delta[:, None]  # the cells of ``s`` an offset away from ``o``'s
            hit = has(q, t)
            met = len(np.unique(t[hit]))
        else:
            hit = has(ko, self._neighbour_delta[:, None] + q[None, :])  # a row per offset, by length
            met = int(np.count_nonzero(hit.any(axis=0)))
        by_offset = hit.any(axis=1)
        if not by_offset.any():
            return math.inf, 0.0
        first = int(by_offset.argmax())
        return float(self._neighbour_len[first]), float(met) / len(s.keys)

    def _contact_score(self, d: float, voxel: float) -> float:
        return min(max(2.0 - d / voxel, 0.0), 1.0)

    # ------------------------------------------------------------------ rules

    def _attached(self, s: Shape, o: Shape, ct: _Contact, voxel: float) -> float:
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

    def _container(self, o: Shape, s: Shape, voxel: float) -> bool:
        c = self.config
        if o.structure is not None or o.fixture or not (o.h <= c.container_max_h_m and o.flat):
            return False
        if o.hi[2] < s.lo[2] + c.rim_cells * voxel:
            return False
        return bool(np.all(s.centre[:2] >= o.lo[:2]) and np.all(s.centre[:2] <= o.hi[:2]))

    def _support(self, a: Shape, b: Shape, ct: _Contact, voxel: float) -> _Support | None:
        """The direction in which one of the pair rests on the other (the larger share), if any."""
        c = self.config
        if ct.d > c.contact_cells * voxel:
            return None
        options = []
        for s, o, f, n, z in (
            (a, b, ct.a_on_b, ct.n_a, ct.za_sup),
            (b, a, ct.b_on_a, ct.n_b, ct.zb_sup),
        ):
            # The subject's centre is above the cells that hold it (the generator's "centre above contact").
            if (
                s.structure is None
                and (f >= c.min_support or n >= c.min_support_columns)
                and s.centre[2] > z + 0.5 * voxel
            ):
                options.append(_Support(s, o, f, n, z))
        return max(options, key=lambda t: (t.f, t.n)) if options else None

    def _rest_predicate(self, sup: _Support, ct: _Contact, voxel: float) -> _Rule:
        c = self.config
        s, o = sup.s, sup.o
        strength = min(1.0, max(sup.f / c.support_full, sup.n / (2.0 * c.min_support_columns)))
        measure = (0.75 + 0.25 * strength) * self._contact_score(ct.d, voxel)
        if self._container(o, s, voxel):
            return s.state.id, "INSIDE", o.state.id, measure, "INSIDE"
        if s.flat:
            return s.state.id, "LYING_ON", o.state.id, measure, "LYING_ON"
        rule = "FURNITURE_ON_FLOOR" if s.fixture and o.structure == "floor" else "STANDING_ON"
        return s.state.id, "STANDING_ON", o.state.id, measure, rule

    def _pair(
        self,
        a: Shape,
        b: Shape,
        ct: _Contact,
        sup: _Support | None,
        held: bool,
        through: bool,
        voxel: float,
    ) -> _Rule | None:
        """The pair's predicate with its rule's own measure (module docstring): ``sup`` is its support if the
        subject rests on nothing it rests on more; ``held``: the subject rests on another object more;
        ``through``: and that one rests on this one (a cube on a block on a shelf)."""
        c = self.config
        a_id, b_id = a.state.id, b.state.id
        # 1. pictures on walls
        for s, o in ((a, b), (b, a)):
            sc = self._attached(s, o, ct, voxel)
            if sc > 0:
                return s.state.id, "ATTACHED_TO", o.state.id, sc, "ATTACHED_TO"
        structure = a.structure is not None or b.structure is not None
        if ct.d <= c.contact_cells * voxel:
            cs = self._contact_score(ct.d, voxel)
            # 2. support
            if sup is not None:
                return self._rest_predicate(sup, ct, voxel)
            if structure:
                # A fixture against a wall or on a floor it does not stand on is not a relation; an object
                # against a wall touches it. Under an object it rests on more, the floor is not a relation.
                if (a.fixture and b.fixture) or held:
                    return None
                return a_id, "TOUCHING", b_id, cs, "TOUCHING_STRUCTURE"
            # 3. contact without support: furniture never touches (it is placed apart); two objects touch
            # when they interpenetrate as much as objects pushed together do in a noisy map.
            if through or a.fixture or b.fixture:
                return a_id, "CLOSE_BY", b_id, cs, "CLOSE_BY_CONTACT"
            p = 1.0 / (1.0 + math.exp(-(ct.shared - c.touch_share) / (0.25 * c.touch_share)))
            name = "TOUCHING" if p >= 0.5 else "CLOSE_BY"
            return a_id, name, b_id, max(p, 1.0 - p) * cs, name + "_OBJECTS"
        # 4. near without contact
        if structure:
            return None
        z = (ct.d - voxel - c.close_by_m) / 0.02
        return a_id, "CLOSE_BY", b_id, 1.0 / (1.0 + math.exp(min(z, 50.0))), "CLOSE_BY"

    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """One predicate (or none) per pair of ``ctx``, sorted by (subject, predicate, object)."""
        rot = up_rotation(ctx.up)
        v = ctx.voxel_size
        shapes: dict[str, Shape] = {}
        pairs: list[tuple[Shape, Shape]] = []
        for a_id, b_id in ctx.pairs:
            if _seq(a_id) > _seq(b_id):
                a_id, b_id = b_id, a_id
            for oid in (a_id, b_id):
                if oid not in shapes:
                    shapes[oid] = Shape(ctx.object(oid), v, rot, self.config, ctx.keys.get(oid))
            a, b = shapes[a_id], shapes[b_id]
            if a.structure is not None and b.structure is not None:
                continue  # the floor meets the walls by construction
            pairs.append((a, b))
        measured = [
            (a, b, ct, self._support(a, b, ct, v))
            for (a, b), ct in zip(pairs, self._contacts(pairs, v), strict=True)
        ]
        # One support per subject: the one most of its columns rest on (then the larger share), so that a
        # cube on a block on a shelf stands on the block, and is close by the shelf.
        best: dict[str, _Support] = {}
        for *_, sup in measured:
            if sup is not None:
                cur = best.get(sup.s.state.id)
                if cur is None or (sup.n, sup.f, sup.z) > (cur.n, cur.f, cur.z):
                    best[sup.s.state.id] = sup
        out: list[Predicate] = []
        for a, b, ct, sup in measured:
            held = sup is not None and best[sup.s.state.id] is not sup
            # Through a thin object: the other one is what the subject's support rests on (a cube on a block on
            # a shelf, a ball in a tray on a table); else a neighbour on the same support (pushed against it).
            under = best.get(best[sup.s.state.id].o.state.id) if held else None  # type: ignore[union-attr]
            through = under is not None and under.o is sup.o  # type: ignore[union-attr]
            r = self._pair(a, b, ct, None if held else sup, held, through, v)
            # Emitted on the rule's own measure; scored by it times the rule's reliability.
            if r is not None and r[3] >= self.config.min_score:
                out.append(Predicate(r[0], r[1], r[2], round(r[3] * _RELIABILITY[r[4]], 6), self.source))
        return tuple(sorted(out, key=lambda p: (p.subject, p.predicate, p.object)))
