"""The mapper's working state of one object and of one prepared segment, and the voxel fit of stage 1.

``Obj`` is mutable (the mapper updates it in place frame by frame) and exports an ``ObjectState``, the record
the store persists; ``Prepared`` is a local segment validated and packed for association.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from service.errors import InvalidInput
from service.ids import object_id, segment_id
from service.mapping import geometry as geo
from service.mapping.cannot_link import Runs, meet
from service.mapping.cannot_link import union as runs_union
from service.mapping.config import PruneConfig, SpuriousConfig
from service.mapping.index import UnionFind
from service.records import (
    FrameInfo,
    LocalGraph,
    LocalSegment,
    MapSpec,
    ObjectState,
    Predicate,
    SegmentRecord,
)

GEOMETRY_SAMPLE = 256
"""Cells of an object's (sorted) voxel set its descriptor is computed from, at most (evenly spaced)."""


class Obj:
    """Mutable working state of one alive object (exported as an ``ObjectState``)."""

    __slots__ = (
        "blocks",
        "bmax",
        "bmin",
        "centroid",
        "cmax",
        "cmin",
        "csum",
        "dense",
        "descriptor",
        "first",
        "id",
        "keys",
        "last",
        "level",
        "n_obs",
        "observed",
        "pending",
        "semantic",
        "seq",
        "vox",
        "weight",
    )

    seq: int
    id: str
    first: int
    last: int
    n_obs: int
    weight: float
    dense: np.ndarray
    semantic: np.ndarray
    keys: np.ndarray
    """Sorted packed voxel keys (``geometry.pack``)."""
    observed: Runs | None
    """Runs of frames the object was observed in (``cannot_link``); None when the map keeps none."""
    level: int
    """Consistent-thinning level of ``keys``."""
    blocks: np.ndarray
    """Sorted packed keys of the spatial-hash blocks the object occupies."""
    centroid: np.ndarray
    bmin: np.ndarray
    bmax: np.ndarray
    descriptor: np.ndarray
    vox: np.ndarray | None
    """``geometry.unpack(keys)`` kept for the rest of a frame once computed (None otherwise: the map does not
    hold every object's cells twice)."""
    cmin: np.ndarray
    """Per-axis smallest cell (int64) of ``keys`` as of the last geometry refresh; with ``cmax``, ``csum``."""
    cmax: np.ndarray
    csum: np.ndarray
    """Per-axis sum of the cells (int64, exact)."""
    pending: list[np.ndarray] | None
    """Keys added since the last geometry refresh when the set only grew since (so the refresh can update
    the box, sums and blocks from them alone); None when it must recompute them from the whole set."""

    def __init__(self, seq: int, oid: str) -> None:
        self.seq = seq
        self.id = oid
        self.vox = None
        self.pending = None
        self.observed = None

    def set_keys(self, keys: np.ndarray, added: np.ndarray | None = None) -> None:
        """A new voxel set; ``added``: its keys beyond the current set, when it contains the current set."""
        self.keys = keys
        self.vox = None
        if added is None or self.pending is None:
            self.pending = None
        else:
            self.pending.append(added)

    def voxels(self) -> np.ndarray:
        """The cells of ``keys``."""
        return geo.unpack(self.keys) if self.vox is None else self.vox

    def absorb_features(self, o: Obj) -> None:
        """Take ``o``'s observations into this object's weighted features, counts and frame range (stage 2's
        merge; the voxels are added by the mapper, which indexes them)."""
        wa, wb = np.float32(self.weight), np.float32(o.weight)
        self.dense = geo.normalise(self.dense * wa + o.dense * wb)
        self.semantic = geo.normalise(self.semantic * wa + o.semantic * wb)
        self.weight = self.weight + o.weight
        self.n_obs += o.n_obs
        self.first = min(self.first, o.first)
        self.last = max(self.last, o.last)

    def to_state(self, retired: int | None = None, reason: str | None = None) -> ObjectState:
        """The record of this state; ``retired``, ``reason``: the frame that retires it and why
        (``records.RETIRED_REASONS``)."""
        return ObjectState(
            id=self.id,
            first_frame=self.first,
            last_frame=self.last,
            n_obs=self.n_obs,
            weight=self.weight,
            centroid=self.centroid.copy(),
            bbox_min=self.bmin.copy(),
            bbox_max=self.bmax.copy(),
            descriptor=self.descriptor.copy(),
            dense=self.dense.copy(),
            semantic=self.semantic.copy(),
            voxels=self.voxels(),
            retired_frame=retired,
            retired_reason=reason,
            observed=self.observed,
        )


@dataclass(frozen=True)
class Prepared:
    """A validated local segment with its packed voxel keys."""

    seg: LocalSegment
    keys: np.ndarray
    weight: float
    sample: np.ndarray
    """An even sample of ``keys`` (``Stage1Config.fit_sample`` at most) on which the fit is measured."""
    dense: np.ndarray
    """The normalised dense feature (computed once per segment)."""


# The packed-key offsets of the lowest cell (dz = -1) of each of the 9 columns of a cell's 3x3x3
# neighbourhood (the cell's own column first): the column's three cells are that key and the next two.
_COLUMNS = np.array(
    [-1] + [(dx << 42) + (dy << 21) - 1 for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy],
    dtype=np.int64,
)


def starts(sizes: Sequence[int] | np.ndarray) -> np.ndarray:
    """Where each of consecutive chunks of these sizes starts in their concatenation (int64)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    out = np.zeros(sizes.shape[0], dtype=np.int64)
    np.cumsum(sizes[:-1], out=out[1:])
    return out


def _in_columns(keys: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """Whether ``keys`` (sorted) holds a key in [lo, lo + 2], elementwise."""
    pos = np.searchsorted(keys, lo)
    found = keys[np.minimum(pos, keys.size - 1)] <= lo + 2
    found &= pos < keys.size
    return found


def fit(sample: np.ndarray, keys: np.ndarray) -> float:
    """Share of the sampled segment cells with an object cell in their 3x3x3 neighbourhood.

    One voxel of slack absorbs depth noise and pose jitter, and the thinned voxel sets of large objects
    (``MappingConfig.max_voxels``) keep a cell near almost every cell of their surface.
    """
    if sample.size == 0 or keys.size == 0:
        return 0.0
    # A column holds an object cell iff the first key >= its lowest cell is at most its highest cell. The
    # cell's own column first: only the cells without a hit there need the other eight.
    hit = _in_columns(keys, sample + _COLUMNS[0])
    rest = sample[~hit]
    if rest.size:
        found = _in_columns(keys, (_COLUMNS[1:, None] + rest[None, :]).ravel())
        hit[~hit] = np.logical_or.reduce(found.reshape(_COLUMNS.size - 1, rest.size), axis=0)
    return float(hit.mean())


def near_overlap(a: np.ndarray, b: np.ndarray, sample: int) -> float:
    """Share of the smaller of two sorted key sets whose cells have a cell of the other within one voxel.

    ``fit`` of an even sample of at most ``sample`` cells of the smaller set against the larger: the overlap
    of two objects with the one voxel of slack that stage 1 grants a segment (ties: ``a`` is the smaller).
    """
    small, big = (a, b) if a.size <= b.size else (b, a)
    step = max(1, -(-small.size // sample))
    return fit(small[::step], big)


def merge_overlap(a: Obj, b: Obj, min_overlap: float, min_near: float | None, sample: int) -> float | None:
    """Stage 2's overlap of two objects when it is enough to merge them, else None: the exact overlap
    (``geometry.overlap``) from ``min_overlap``, or else the ``near_overlap`` share from ``min_near``."""
    ov = geo.overlap(a.keys, a.level, b.keys, b.level)
    if ov >= min_overlap:
        return ov
    if min_near is not None:
        near = near_overlap(a.keys, b.keys, sample)
        if near >= min_near:
            return near
    return None


def _spurious(o: Obj, sp: SpuriousConfig) -> bool:
    return sp.enabled and o.n_obs <= sp.max_obs and int(o.keys.size) < sp.min_voxels


def _prunable(o: Obj, pr: PruneConfig) -> bool:
    if not pr.enabled:
        return False
    return o.n_obs < pr.min_observations or (pr.min_cells is not None and int(o.keys.size) < pr.min_cells)


def tentative(o: Obj, spurious: SpuriousConfig, prune: PruneConfig) -> bool:
    """Whether a rule (``SpuriousConfig``, ``PruneConfig``) retires ``o`` once its last observation is old
    enough (``retire_reason``). Such an object never leaves memory (``eviction``) before it is decided."""
    return _spurious(o, spurious) or _prunable(o, prune)


def retire_reason(o: Obj, frame_idx: int, spurious: SpuriousConfig, prune: PruneConfig) -> str | None:
    """``spurious`` or ``pruned`` when that rule retires the object in frame ``frame_idx``, else None.

    A function of the object's stored state alone (observations, cells, last frame), so a resumed mapper
    decides as an uninterrupted one. The spurious rule is asked first: an object both retire is spurious."""
    if _spurious(o, spurious) and o.last <= frame_idx - spurious.grace_frames:
        return "spurious"
    if _prunable(o, prune) and o.last <= frame_idx - prune.grace_frames:
        return "pruned"
    return None


def segment_records(
    map_id: str, frame: int, prepared: Sequence[Prepared], seg_obj: Sequence[int]
) -> tuple[SegmentRecord, ...]:
    """A frame's observations as the segments layer stores them: segment j assigned to object ``seg_obj[j]``
    (its stage-1 object, before any merge of the frame)."""
    return tuple(
        SegmentRecord(
            id=segment_id(map_id, frame, j),
            object_id=object_id(map_id, seg_obj[j]),
            centroid=np.asarray(p.seg.centroid, dtype=np.float32),
            bbox_min=np.asarray(p.seg.bbox_min, dtype=np.float32),
            bbox_max=np.asarray(p.seg.bbox_max, dtype=np.float32),
            descriptor=np.asarray(p.seg.descriptor, dtype=np.float32),
            n_points=int(p.seg.points.shape[0]),
            view_score=float(p.seg.view_score),
            pixel_box=(
                int(p.seg.pixel_box[0]),
                int(p.seg.pixel_box[1]),
                int(p.seg.pixel_box[2]),
                int(p.seg.pixel_box[3]),
            ),
            dense=np.asarray(p.seg.dense, dtype=np.float32),
            semantic=np.asarray(p.seg.semantic, dtype=np.float32),
            voxels=np.asarray(p.seg.voxels, dtype=np.int32).reshape(-1, 3),
        )
        for j, p in enumerate(prepared)
    )


def frame_info(local: LocalGraph) -> FrameInfo:
    """The frames-layer record of a local graph's frame."""
    return FrameInfo(
        frame_idx=int(local.frame_idx),
        timestamp=float(local.timestamp),
        T_world_cam=np.asarray(local.T_world_cam, dtype=np.float64),
        K=np.asarray(local.K, dtype=np.float64),
        width=int(local.width),
        height=int(local.height),
    )


def set_geometry(objs: Sequence[Obj], vs: float) -> None:
    """Box, centroid and descriptor of objects whose per-axis cell extremes and sums are up to date.

    The box and centroid come from the exact integer extremes and sums; the descriptor
    (``service.descriptor``) from an evenly spaced sample of the sorted cells: a deterministic function of the
    voxel set, at a fraction of the cost for large objects.
    """
    omin = np.stack([o.cmin for o in objs]).astype(np.float64)
    omax = np.stack([o.cmax for o in objs]).astype(np.float64)
    osum = np.stack([o.csum for o in objs]).astype(np.float64)
    size = np.array([o.keys.size for o in objs], dtype=np.float64)
    bmin = (omin * vs).astype(np.float32)
    bmax = ((omax + 1.0) * vs).astype(np.float32)
    centroid = ((osum / size[:, None] + 0.5) * vs).astype(np.float32)
    samples = [o.keys[:: max(1, o.keys.size // GEOMETRY_SAMPLE)] for o in objs]
    centres = (geo.unpack(np.concatenate(samples)).astype(np.float64) + 0.5) * vs
    d = geo.descriptors(centres, starts([x.size for x in samples])).astype(np.float64)
    # Voxel centres span one cell less than the surfaces they sample.
    d[:, 6:9] += vs
    d[:, 9] = d[:, 6:9].max(axis=1)
    d[:, 10] = d[:, 6] * d[:, 7] * d[:, 8]
    desc = d.astype(np.float32)
    for i, o in enumerate(objs):
        o.bmin, o.bmax, o.centroid, o.descriptor = bmin[i], bmax[i], centroid[i], desc[i]


def refresh(objs: Sequence[Obj], vs: float, cap: int, block: int, frame_vox: list[Obj]) -> None:
    """Box, centroid, descriptor, thinning level and hash blocks of objects whose voxels changed.

    One vectorised pass over all their cells (per-object reductions over the concatenation), because
    per-object numpy calls dominate the frame time otherwise. Every value is a function of the object's
    voxel set alone (and of the cells it gained since its last refresh, which fold in exactly). An object whose
    cells are unpacked here keeps them (``Obj.vox``) for the rest of the frame and is listed in ``frame_vox``.
    """
    todo: list[Obj] = []
    cells: list[np.ndarray] = []
    grown: list[bool] = []
    for o in objs:
        if not o.keys.size:
            zero = np.zeros(3, dtype=np.float32)
            o.centroid, o.bmin, o.bmax = zero, zero.copy(), zero.copy()
            o.descriptor = np.zeros(11, dtype=np.float32)
            o.level, o.blocks = 0, np.zeros(0, dtype=np.int64)
            o.pending = None
            continue
        if o.pending is not None and not o.pending:
            continue  # the voxel set has not changed since its last refresh
        if o.pending is None:
            o.vox = geo.unpack(o.keys)  # for its state at the end of the frame
            frame_vox.append(o)
            cells.append(o.vox)
        else:
            cells.append(geo.unpack(o.pending[0] if len(o.pending) == 1 else np.concatenate(o.pending)))
        todo.append(o)
        grown.append(o.pending is not None)
    if not todo:
        return
    counts = np.array([c.shape[0] for c in cells], dtype=np.int64)
    first = starts(counts)
    allc = np.concatenate(cells)
    # Integer extremes and sums are exact, so these equal float64 reductions over all the cells.
    cmin = np.minimum.reduceat(allc, first, axis=0).astype(np.int64)
    cmax = np.maximum.reduceat(allc, first, axis=0).astype(np.int64)
    csum = np.add.reduceat(allc.astype(np.int64), first, axis=0)
    block_keys = geo.pack_raw(np.floor_divide(allc, block))
    ends = first + counts
    for i, o in enumerate(todo):
        cell_blocks = geo.unique_sorted(block_keys[first[i] : ends[i]])
        if grown[i]:  # the set only grew: fold the added cells in
            o.cmin = np.minimum(o.cmin, cmin[i])
            o.cmax = np.maximum(o.cmax, cmax[i])
            o.csum = o.csum + csum[i]
            o.blocks = geo.union(o.blocks, cell_blocks)
        else:
            o.cmin, o.cmax, o.csum, o.blocks = cmin[i], cmax[i], csum[i], cell_blocks
        o.pending = []
        o.level = geo.level_of(o.keys, cap)
    set_geometry(todo, vs)


def from_state(st: ObjectState, seq: int, cap: int, block: int) -> Obj:
    """The working state of an alive object from its stored state (a resumed map, an evicted object read back).

    Exactly the state the mapper held when the object was committed: the counts, features and box as stored
    (bit-exact), the voxel set from its cells, and what derives from that set alone (thinning level, hash
    blocks, per-axis cell extremes and sums); the next geometry refresh, as after any refresh, folds in the
    cells the set gains (or recomputes all from the whole set when it is thinned).
    """
    o = Obj(seq, st.id)
    o.first, o.last, o.n_obs, o.weight = (
        int(st.first_frame),
        int(st.last_frame),
        int(st.n_obs),
        float(st.weight),
    )
    o.dense = np.asarray(st.dense, dtype=np.float32).copy()
    o.semantic = np.asarray(st.semantic, dtype=np.float32).copy()
    cells = np.asarray(st.voxels).reshape(-1, 3)
    o.set_keys(geo.pack(cells))
    o.level = geo.level_of(o.keys, cap)
    o.blocks = geo.unique_sorted(geo.pack_raw(np.floor_divide(cells, block)))
    if o.keys.size and o.keys.size == cells.shape[0]:
        # Distinct cells: their extremes and sums are the set's, so the next refresh folds in only new cells.
        per_axis = np.ascontiguousarray(cells.T, dtype=np.int64)
        o.cmin, o.cmax, o.csum = per_axis.min(axis=1), per_axis.max(axis=1), per_axis.sum(axis=1)
        o.pending = []
    o.centroid = np.asarray(st.centroid, dtype=np.float32).copy()
    o.bmin = np.asarray(st.bbox_min, dtype=np.float32).copy()
    o.bmax = np.asarray(st.bbox_max, dtype=np.float32).copy()
    o.descriptor = np.asarray(st.descriptor, dtype=np.float32).copy()
    o.observed = st.observed
    return o


MIN_WEIGHT = 1e-3
"""Smallest observation weight of a segment (its view score, at least this)."""


def prepare(local: LocalGraph, spec: MapSpec, fit_sample: int) -> list[Prepared]:
    """A frame's segments validated against the map's dimensions and packed for association.

    Raises:
        InvalidInput: a segment's features do not have the map's dimensions, or its view score is not finite.
    """
    out = []
    # The cells of all segments packed in one pass; each segment's keys are then a sorted slice.
    cells = [np.asarray(seg.voxels).reshape(-1, 3) for seg in local.segments]
    first = starts([c.shape[0] for c in cells])
    packed = geo.pack_raw(np.concatenate(cells)) if cells else np.zeros(0, dtype=np.int64)
    for j, seg in enumerate(local.segments):
        if seg.dense.shape != (spec.dense_dim,):
            raise InvalidInput(
                f"frame {local.frame_idx} segment {j}: dense feature has shape {seg.dense.shape}, "
                f"expected ({spec.dense_dim},) for map {spec.map_id}"
            )
        if seg.semantic.shape != (spec.semantic_dim,):
            raise InvalidInput(
                f"frame {local.frame_idx} segment {j}: semantic feature has shape {seg.semantic.shape}, "
                f"expected ({spec.semantic_dim},) for map {spec.map_id}"
            )
        vs = float(seg.view_score)
        if not math.isfinite(vs):
            raise InvalidInput(
                f"frame {local.frame_idx} segment {j}: view_score is {vs}, expected a number in (0, 1]"
            )
        keys = geo.unique_sorted(packed[first[j] : first[j] + cells[j].shape[0]])
        step = max(1, -(-keys.size // fit_sample))
        out.append(Prepared(seg, keys, max(vs, MIN_WEIGHT), keys[::step], geo.normalise(seg.dense)))
    return out


def merge_groups(
    edges: list[tuple[int, int, float]],
    n_obs: Callable[[int], int],
    bridge_min_obs: int | None,
    runs: Callable[[int], Runs | None] | None = None,
) -> dict[int, list[int]]:
    """The groups to merge (root -> sorted members): union-find over the edges, so chains collapse at once.

    One guard (``Stage2Config.bridge_min_obs``): two groups that each hold an established object (observed at
    least that often) join only through an edge between two established members, never through a fragment
    that overlaps both. Edges are taken strongest overlap first, so a bridging fragment joins the group it
    overlaps most. With ``runs`` (an object's observation frames, ``cannot_link``), two groups whose members
    were observed in a common frame never join.
    """
    k = bridge_min_obs
    seen: dict[int, Runs] = {}

    def seen_of(root: int) -> Runs:
        if root not in seen:
            seen[root] = (runs(root) if runs is not None else None) or ()
        return seen[root]

    uf = UnionFind()
    direct = {(a, b) for a, b, _ in edges}
    established: dict[int, frozenset[int]] = {}

    def est(root: int) -> frozenset[int]:
        # A root never joined is a group of its own.
        if root not in established:
            mature = k is not None and n_obs(root) >= k
            established[root] = frozenset((root,) if mature else ())
        return established[root]

    for a, b, _ in sorted(edges, key=lambda e: (-e[2], e[0], e[1])):
        ra, rb = uf.find(a), uf.find(b)
        if ra == rb:
            continue
        ea, eb = est(ra), est(rb)
        if ea and eb and not any((min(x, y), max(x, y)) in direct for x in ea for y in eb):
            continue  # two established objects with no direct evidence: a bridge, not a duplicate
        if runs is not None:
            sa, sb = seen_of(ra), seen_of(rb)
            if meet(sa, sb):
                continue  # observed as two segments of one frame: two things
            seen[min(ra, rb)] = runs_union(sa, sb)
        uf.union(a, b)
        established[min(ra, rb)] = ea | eb
    return uf.groups()


class LivePredicates:
    """The map's live predicates, indexed by the objects they relate: a frame's look-ups follow its objects,
    not the map."""

    def __init__(self) -> None:
        self.by_key: dict[tuple[str, str, str], Predicate] = {}
        self._of: dict[str, set[tuple[str, str, str]]] = {}

    def of(self, object_id: str) -> set[tuple[str, str, str]] | tuple[()]:
        """The (subject, predicate, object) keys of the live predicates ``object_id`` takes part in."""
        return self._of.get(object_id, ())

    def add(self, p: Predicate) -> None:
        k = (p.subject, p.predicate, p.object)
        self.by_key[k] = p
        self._of.setdefault(p.subject, set()).add(k)
        self._of.setdefault(p.object, set()).add(k)

    def remove(self, k: tuple[str, str, str]) -> None:
        self.by_key.pop(k, None)
        for oid in (k[0], k[2]):
            keys = self._of.get(oid)
            if keys is not None:
                keys.discard(k)
                if not keys:
                    del self._of[oid]

    def ordered(self) -> tuple[Predicate, ...]:
        return tuple(self.by_key[k] for k in sorted(self.by_key))
