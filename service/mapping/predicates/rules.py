"""Geometric predicate rules: one predicate per candidate pair, from voxels, relative to the map's up axis.

The rules reproduce the semantics the generated scenes are labelled with (``service.sources.sim``: contacts
of the settled physics, support normals, containers, pictures on walls), measured on what a map has: the
objects' voxel centres, rotated into the *up frame* (``z`` along the up axis, ``PredicateContext.up``).
Every extent below is robust: the 2nd to 98th percentile of the voxel centres (all of them under 100
voxels) plus one voxel, so that a few noisy voxels do not move a surface.

Shape of one object:

- *structure*: a floor (both horizontal extents >= ``structure_min_m``, height <= ``structure_thin_m``) or a
  wall (height and longest horizontal extent >= ``structure_min_m``, the other horizontal extent <=
  ``structure_thin_m``). Two structures never relate (the floor meets the walls by construction).
- *fixture*: a structure or an object at least ``fixture_height_m`` tall (furniture, pictures): two
  fixtures in contact are not TOUCHING (furniture against a wall is not a relation users ask for).
- *flat*: height < ``flat_ratio`` x its longest horizontal extent (oriented by a PCA of the footprint).

Contact: the voxel centres of the pair nearer than ``contact_cells`` voxels (face and edge neighbours, not
a one-cell gap). A contact is *vertical from below* when the subject's voxel lies above the other's within
45 degrees of up (``dz >= |d| cos 45``), as the ground truth's support normal; *inclined* between 0.3 and
that. The bottom band of a subject is its voxels within ``bottom_band_cells`` of its robust bottom.

For a pair, in this order (the first that holds gives the pair's single predicate):

1. ``ATTACHED_TO``: the subject touches a wall, hangs (its bottom >= ``hang_m`` above the wall's bottom)
   and is thin along the wall's normal (<= ``plate_m``).
2. ``STANDING_ON`` / ``LYING_ON`` / ``INSIDE`` (support): a share ``f`` of the subject's bottom band has a
   vertical contact from below with the other object (``f >= min_support``), and the subject's centre is
   above the other's. When both directions qualify the larger share wins. The supported subject is
   ``INSIDE`` when the support is a container: height <= ``container_max_h_m``, flat, with a rim rising
   ``rim_cells`` voxels above the subject's bottom, and the subject's centre over the container's
   footprint; else ``LYING_ON`` if the subject is flat, ``STANDING_ON`` if not.
3. ``SUPPORTED_BY``: no support, but the subject rests on inclined contacts: its bottom is above the
   other's bottom by ``lifted_cells`` voxels and its centre above the other's.
4. ``TOUCHING`` (symmetric, subject = the older object): in contact, not two fixtures.
5. ``CLOSE_BY`` (symmetric): no contact, neither a structure, the surface gap (the centres' distance less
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
from service.mapping.predicates.base import PredicateContext
from service.records import ObjectState, Predicate

_MAX_ZONE_POINTS = 4096
_COS45 = math.cos(math.radians(45.0))
_INCLINED = 0.3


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


class _Shape:
    """What the rules read of one object, in the up frame (computed once per ``predict`` call)."""

    __slots__ = (
        "axis",
        "centre",
        "e1",
        "e2",
        "fixture",
        "flat",
        "h",
        "hi",
        "lo",
        "pts",
        "raw_hi",
        "raw_lo",
        "state",
        "structure",
    )

    def __init__(self, s: ObjectState, voxel: float, rot: np.ndarray | None, c: RulesPredicateConfig):
        self.state = s
        pts = (np.asarray(s.voxels, np.float64).reshape(-1, 3) + 0.5) * voxel
        if rot is not None:
            pts = pts @ rot.T
        self.pts = pts
        if len(pts) >= 100:
            lo, hi = np.percentile(pts, [2.0, 98.0], axis=0)
        elif len(pts):
            lo, hi = pts.min(axis=0), pts.max(axis=0)
        else:
            lo = hi = np.zeros(3)
        self.lo, self.hi = lo, hi
        self.raw_lo = pts.min(axis=0) if len(pts) else lo
        self.raw_hi = pts.max(axis=0) if len(pts) else hi
        self.centre = pts.mean(axis=0) if len(pts) else np.zeros(3)
        self.h = float(hi[2] - lo[2]) + voxel
        xy = pts[:, :2] - self.centre[:2]
        axis = np.array([1.0, 0.0])
        if len(pts) >= 3:
            cov = xy.T @ xy
            w, v = np.linalg.eigh(cov)
            axis = v[:, int(np.argmax(w))]
            if axis[0] < 0 or (axis[0] == 0 and axis[1] < 0):
                axis = -axis
        self.axis = axis
        if len(pts):
            p1 = xy @ axis
            p2 = xy @ np.array([-axis[1], axis[0]])
            q = [2.0, 98.0] if len(pts) >= 100 else [0.0, 100.0]
            e1 = float(np.subtract(*np.percentile(p1, q[::-1]))) + voxel
            e2 = float(np.subtract(*np.percentile(p2, q[::-1]))) + voxel
        else:
            e1 = e2 = 0.0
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


class _Contact:
    """Contact measurements of one pair (a, b): distance, and contact counts by direction."""

    __slots__ = ("a_on_b", "b_on_a", "d", "incl_a", "incl_b", "n_a", "n_b", "za_sup", "zb_sup")

    def __init__(
        self,
        d: float,
        a_on_b: float = 0.0,
        b_on_a: float = 0.0,
        incl_a: int = 0,
        incl_b: int = 0,
        n_a: int = 0,
        n_b: int = 0,
        za_sup: float = math.inf,
        zb_sup: float = math.inf,
    ) -> None:
        self.d = d
        self.a_on_b, self.b_on_a = a_on_b, b_on_a
        """Share of a's bottom band resting on b (vertical contacts from below), and the converse."""
        self.incl_a, self.incl_b = incl_a, incl_b
        """Inclined contacts with a (b) above."""
        self.n_a, self.n_b = n_a, n_b
        """Points of a (b) in contact."""
        self.za_sup, self.zb_sup = za_sup, zb_sup
        """Mean height of the support points under a (under b)."""


def _zone(sh: _Shape, other: _Shape, reach: float) -> np.ndarray:
    """The points of ``sh`` within ``reach`` of ``other``'s (raw) box, regularly sub-sampled to a cap."""
    lo, hi = other.raw_lo - reach, other.raw_hi + reach
    p = sh.pts
    ok = np.all((p >= lo) & (p <= hi), axis=1)
    z = p[ok]
    if len(z) > _MAX_ZONE_POINTS:
        z = z[:: math.ceil(len(z) / _MAX_ZONE_POINTS)]
    return z


class RulesPredicateModel:
    """Geometric rules (see the module docstring)."""

    source = "rules"

    def __init__(self, config: RulesPredicateConfig | None = None) -> None:
        self.config = config or RulesPredicateConfig()

    # ------------------------------------------------------------------ measurements

    def _contact(self, a: _Shape, b: _Shape, voxel: float) -> _Contact:
        c = self.config
        gap = float(np.max(np.maximum(a.raw_lo - b.raw_hi, b.raw_lo - a.raw_hi)))
        reach = c.close_by_m + 2 * voxel
        if gap > reach:
            return _Contact(gap)
        za, zb = _zone(a, b, reach), _zone(b, a, reach)
        if not len(za) or not len(zb):
            return _Contact(max(gap, reach))
        tb = cKDTree(zb)
        d1, _ = tb.query(za, k=1)
        d = float(np.min(d1))
        cd = c.contact_cells * voxel
        if d > cd:
            return _Contact(d)
        # Every contact pair (a point, b point) closer than the contact distance.
        ta = cKDTree(za)
        pairs = ta.query_ball_tree(tb, cd)
        ia = np.repeat(np.arange(len(za)), [len(x) for x in pairs])
        ib = np.fromiter((j for x in pairs for j in x), dtype=np.int64, count=len(ia))
        v = za[ia] - zb[ib]
        n = np.linalg.norm(v, axis=1)
        up_a = v[:, 2] >= _COS45 * n - 1e-9  # a above b, within 45 degrees of up
        up_b = -v[:, 2] >= _COS45 * n - 1e-9
        moving = n > 1e-9
        band = c.bottom_band_cells * voxel
        a_bottom = za[:, 2] <= a.lo[2] + band
        b_bottom = zb[:, 2] <= b.lo[2] + band
        ka = up_a & moving & a_bottom[ia]
        kb = up_b & moving & b_bottom[ib]
        sup_a, sup_b = np.unique(ia[ka]), np.unique(ib[kb])
        za_sup = float(zb[ib[ka], 2].mean()) if ka.any() else math.inf
        zb_sup = float(za[ia[kb], 2].mean()) if kb.any() else math.inf
        # The share of the subject's bottom band (within the contact zone) that rests on the other object.
        fa = len(sup_a) / max(int(np.count_nonzero(a_bottom)), 1)
        fb = len(sup_b) / max(int(np.count_nonzero(b_bottom)), 1)
        incl_a = int(np.count_nonzero(moving & (v[:, 2] >= _INCLINED * n) & ~up_a))
        incl_b = int(np.count_nonzero(moving & (-v[:, 2] >= _INCLINED * n) & ~up_b))
        return _Contact(d, fa, fb, incl_a, incl_b, len(np.unique(ia)), len(np.unique(ib)), za_sup, zb_sup)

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
        xy = s.pts[:, :2] @ normal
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
            # 3. resting on an inclined contact
            lift = c.lifted_cells * voxel
            for s, o, n_incl in ((a, b, ct.incl_a), (b, a, ct.incl_b)):
                if (
                    n_incl >= c.min_inclined
                    and s.structure is None
                    and s.lo[2] > o.lo[2] + lift
                    and s.centre[2] > o.centre[2]
                    and s.lo[2] > o.hi[2] - 0.5 * o.h
                ):
                    return Predicate(s.state.id, "SUPPORTED_BY", o.state.id, round(0.5 * cs, 6), src)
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
