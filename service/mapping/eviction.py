"""Memory flat in map size: objects out of view leave the mapper's memory and come back from the store.

With ``MappingConfig.eviction.after_frames = N`` an object neither observed nor read back for N frames is
*evicted*: its working state leaves memory (the store holds it, as committed) and only a compact summary stays
(``Summaries``: its sequence number and the grid cells, voxel blocks and regions its box covers, 80 bytes).
Each frame reads back, before it changes anything, every evicted object the frame's computation could look at,
so association gives exactly what it gives with every object in memory:

1. **stage 1** looks at the objects registered in the box-grid cells of a segment's box: the evicted ones whose
   grid range meets a segment's are read back;
2. **stage 2** looks at the objects sharing a voxel block with an object of this frame, whose cells are the
   segment's and those of the stage-1 candidate it joins: the evicted ones whose block range meets the block
   range of the segment's cells or of one of its candidates are read back with those of step 1, in one read
   (an object's block range comes from its box, which is its cell extremes: ``block_ranges``);
3. **predicates** look at the live predicates of the objects of touching pairs and at both their ends: the
   predicates of an object in memory stay in memory (those with both ends evicted leave with them and come back
   with either), and the ends still evicted are read back when the frame's pairs are known.

Reading back more than needed changes nothing (an object in memory is only looked at when a frame needs it),
so each step reads a superset. Tentative objects (which a retirement rule may still retire) are never evicted.
The loader (``RegionLoader``) must give what the map's committed deltas hold: the worker commits each frame
before it associates the next one, and an object is evicted at least one frame after its last change.

A read-back object is the ``objects.from_state`` of its stored state: the state a resumed map starts from,
which continues the map exactly (bit-exact features and boxes, the voxel set, and what derives from it); or,
while it is in the cache of evicted objects (``EvictionConfig.cache_mib``, ``service.mapping.evicted_cache``),
the very state that left memory, with the predicates that left with it.

**Reading ahead** (``EvictionConfig.read_ahead``, ``service.mapping.readahead``): the read of steps 1 and 2
depends only on the mapper's state after the frame before and on the new frame's segments, so it can run on a
thread of its own while the caller commits the frame before (the worker does when perception is ahead of it).
It reads what a read after that commit would: an object evicted once the frame before is integrated was not
changed by it (it was idle), so its stored state is final, and of the predicates read only those with both
ends evicted or read are taken (a predicate with an end in memory is held in memory already, and the pending
commit may still be removing it from the store); after the commit the store holds no other, so the filter
changes nothing there. The read is used only by the ``integrate`` of that very graph with nothing integrated
in between.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from service.errors import InvalidInput
from service.ids import object_id, object_seq
from service.mapping.config import MappingConfig
from service.mapping.evicted_cache import EvictedCache
from service.mapping.index import BoxGrid
from service.mapping.objects import Obj, Prepared, from_state
from service.records import FrameDelta, MapState, ObjectState, Predicate

REGION_M = 4.0
"""Side (metres) of the regions that index the summaries of evicted objects."""
_PAD_M = 1e-3
"""Slack (metres) added around a query box against rounding: a query may return more, never less."""
_EMPTY = np.zeros(0, dtype=np.int64)


def grid_ranges(bmin: np.ndarray, bmax: np.ndarray, cell: float) -> np.ndarray:
    """``index.cell_range`` of boxes (K, 3) and (K, 3) at once ((K, 6) int64: the same floors in float64)."""
    lo, hi = np.asarray(bmin, np.float64).reshape(-1, 3), np.asarray(bmax, np.float64).reshape(-1, 3)
    return np.concatenate([np.floor(lo / cell), np.floor(hi / cell)], axis=1).astype(np.int64)


def block_ranges(bmin: np.ndarray, bmax: np.ndarray, voxel_size: float, block: int) -> np.ndarray:
    """The voxel blocks ((K, 6) int64: lowest, then highest) of objects from their boxes (K, 3) and (K, 3): a box
    is the object's cell extremes times the voxel size (``objects.set_geometry``), so its cells come back exactly
    (an object without cells has the zero box: the empty range 0..-1)."""
    lo = np.rint(np.asarray(bmin, np.float64).reshape(-1, 3) / voxel_size).astype(np.int64)
    hi = np.rint(np.asarray(bmax, np.float64).reshape(-1, 3) / voxel_size).astype(np.int64) - 1
    return np.concatenate([lo // block, hi // block], axis=1)


@dataclass(frozen=True)
class IdleBoxes:
    """A resumed map's idle objects as the store gives them without their state: ids and stored boxes."""

    ids: tuple[str, ...] = ()
    bbox_min: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    bbox_max: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


class RegionLoader(Protocol):
    """Where evicted objects are read back from: the map's committed state."""

    def load_objects(self, ids: Sequence[str]) -> tuple[list[ObjectState], list[Predicate]]:
        """The stored states of these alive objects, and the live predicates with an end among them."""
        ...


class StoreLoader:
    """``RegionLoader`` over the store (``MapStore.load_objects``: by id, through the uniqueness index)."""

    def __init__(self, store: Any, map_id: str) -> None:
        self._store, self._map_id = store, map_id
        self.reads = 0
        self.objects_read = 0

    def load_objects(self, ids: Sequence[str]) -> tuple[list[ObjectState], list[Predicate]]:
        self.reads += 1
        self.objects_read += len(ids)
        result: tuple[list[ObjectState], list[Predicate]] = self._store.load_objects(self._map_id, ids)
        return result


class MemoryLoader:
    """What a store holds after the deltas given to ``apply``, in memory: a ``RegionLoader`` for tests.

    Args:
        state: the map's state to start from (None: an empty map).
    """

    def __init__(self, state: MapState | None = None) -> None:
        self.objects: dict[str, ObjectState] = {}
        self.predicates: dict[tuple[str, str, str], Predicate] = {}
        self.reads = 0
        self._lock = threading.Lock()
        """A read ahead (``service.mapping.readahead``) runs on its own thread, beside the caller's ``apply``: each is atomic, as a
        transaction is."""
        if state is not None:
            self.objects = {o.id: o for o in state.objects if o.retired_frame is None}
            self.predicates = {(p.subject, p.predicate, p.object): p for p in state.predicates}

    def apply(self, delta: FrameDelta) -> None:
        """Commit a frame's delta: its objects' states, its merges' and removals' retired predicates."""
        with self._lock:
            self._apply(delta)

    def _apply(self, delta: FrameDelta) -> None:
        for o in delta.objects:
            if o.retired_frame is None:
                self.objects[o.id] = o
            else:
                self.objects.pop(o.id, None)
        for k in delta.predicates_removed:
            self.predicates.pop(k, None)
        for p in delta.predicates:
            self.predicates[(p.subject, p.predicate, p.object)] = p
        # A retired object's predicates are retired with it (the store's commit does the same).
        gone = [k for k in self.predicates if k[0] not in self.objects or k[2] not in self.objects]
        for k in gone:
            del self.predicates[k]

    def load_objects(self, ids: Sequence[str]) -> tuple[list[ObjectState], list[Predicate]]:
        with self._lock:
            self.reads += 1
            want = set(ids)
            objs = [self.objects[i] for i in ids if i in self.objects]
            preds = [p for k, p in self.predicates.items() if k[0] in want or k[2] in want]
            return objs, preds


class Summaries:
    """The evicted objects: per object its sequence number, the box-grid cells, the voxel blocks and the regions
    its box covers (int32 rows, sorted by sequence number), indexed by the ``REGION_M`` regions its box meets."""

    def __init__(self) -> None:
        self.seqs = _EMPTY
        self.rows = np.zeros((0, 18), dtype=np.int32)
        """Per evicted object, each as lowest x y z then highest x y z: its grid cells, its voxel blocks, its
        regions."""
        self._regions: dict[tuple[int, int, int], np.ndarray] = {}
        """Region -> the sequence numbers of the evicted objects that meet it (int64 arrays: a set per region
        took three times the memory at 50,000 objects)."""

    def __len__(self) -> int:
        return int(self.seqs.size)

    def __contains__(self, seq: int) -> bool:
        i = int(np.searchsorted(self.seqs, seq))
        return i < self.seqs.size and int(self.seqs[i]) == seq

    @staticmethod
    def _region_ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The regions ((K, 6): lowest, then highest) that boxes (K, 3) and (K, 3) meet, with ``_PAD_M`` slack."""
        lo, hi = np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3)
        return np.concatenate(
            [np.floor((lo - _PAD_M) / REGION_M), np.floor((hi + _PAD_M) / REGION_M)], axis=1
        )

    @staticmethod
    def _keys(r: Sequence[int]) -> Iterable[tuple[int, int, int]]:
        for i in range(int(r[0]), int(r[3]) + 1):
            for j in range(int(r[1]), int(r[4]) + 1):
                for k in range(int(r[2]), int(r[5]) + 1):
                    yield (i, j, k)

    def _by_region(self, seqs: list[int], regions: list[list[int]]) -> dict[tuple[int, int, int], list[int]]:
        """The sequence numbers per region key, of objects meeting these region ranges."""
        out: dict[tuple[int, int, int], list[int]] = {}
        for seq, r in zip(seqs, regions, strict=True):
            for key in self._keys(r):
                out.setdefault(key, []).append(seq)
        return out

    def add(
        self, seqs: np.ndarray, bmin: np.ndarray, bmax: np.ndarray, blocks: np.ndarray, grid_cell: float
    ) -> None:
        """Record the summaries of objects leaving memory: sequence numbers (K,), boxes (K, 3) and (K, 3) as the
        box grid registers them, voxel-block ranges (K, 6: lowest, then highest)."""
        if not len(seqs):
            return
        bmin, bmax = np.asarray(bmin, np.float64), np.asarray(bmax, np.float64)
        rows = np.empty((len(seqs), 18), dtype=np.int32)
        rows[:, :6] = grid_ranges(bmin, bmax, grid_cell)
        rows[:, 6:12] = blocks
        rows[:, 12:] = self._region_ranges(bmin, bmax)
        for key, new in self._by_region(np.asarray(seqs).tolist(), rows[:, 12:].tolist()).items():
            have = self._regions.get(key)
            arr = np.array(new, dtype=np.int64)
            self._regions[key] = arr if have is None else np.concatenate([have, arr])
        seqs = np.asarray(seqs, dtype=np.int64)
        order = np.argsort(seqs, kind="stable")
        at = np.searchsorted(self.seqs, seqs[order])
        self.seqs = np.insert(self.seqs, at, seqs[order])
        self.rows = np.insert(self.rows, at, rows[order], axis=0)

    def remove(self, seqs: np.ndarray) -> None:
        """Forget the summaries of objects read back (sorted sequence numbers, all evicted)."""
        if not seqs.size:
            return
        idx = np.searchsorted(self.seqs, seqs)
        for key, gone in self._by_region(seqs.tolist(), self.rows[idx, 12:].tolist()).items():
            have = self._regions[key]
            left = have[~np.isin(have, gone)]
            if left.size:
                self._regions[key] = left
            else:
                del self._regions[key]
        keep = np.ones(self.seqs.size, dtype=bool)
        keep[idx] = False
        self.seqs, self.rows = self.seqs[keep], self.rows[keep]

    def query_each(self, boxes_m: np.ndarray, ranges: np.ndarray, grid: bool) -> list[np.ndarray]:
        """Per query ``q``, the sorted sequence numbers of the evicted objects whose grid range (``grid``) or
        block range meets ``ranges[q]`` ((Q, 6) int: lo, hi), within the metre box ``boxes_m[q]`` ((Q, 6))."""
        if not self.seqs.size or not len(ranges):
            return [_EMPTY] * len(ranges)
        found: list[np.ndarray] = []
        col = 0 if grid else 6
        regions = self._region_ranges(np.asarray(boxes_m)[:, :3], np.asarray(boxes_m)[:, 3:]).tolist()
        for reg, rng in zip(regions, ranges, strict=True):
            cands = [self._regions[k] for k in self._keys(reg) if k in self._regions]
            if not cands:
                found.append(_EMPTY)
                continue
            c = np.unique(np.concatenate(cands))
            r = self.rows[np.searchsorted(self.seqs, c)]
            lo, hi = r[:, col : col + 3], r[:, col + 3 : col + 6]
            found.append(c[np.all((lo <= rng[3:]) & (hi >= rng[:3]), axis=1)])
        return found

    def query(self, boxes_m: np.ndarray, ranges: np.ndarray, grid: bool) -> np.ndarray:
        """Sorted sequence numbers of the evicted objects whose grid range (``grid``) or block range meets one
        of ``ranges`` ((Q, 6) int: lo, hi), each within the metre box ``boxes_m[q]`` ((Q, 6): lo, hi)."""
        found = self.query_each(boxes_m, ranges, grid)
        return np.unique(np.concatenate(found)) if found else _EMPTY

    def rows_of(self, seqs: np.ndarray) -> np.ndarray:
        """The summary rows of evicted objects (sorted sequence numbers, all evicted)."""
        return self.rows[np.searchsorted(self.seqs, seqs)]

    def among(self, seqs: np.ndarray) -> np.ndarray:
        """Those of ``seqs`` (sorted) that are evicted."""
        if not seqs.size or not self.seqs.size:
            return _EMPTY
        i = np.minimum(np.searchsorted(self.seqs, seqs), self.seqs.size - 1)
        return seqs[self.seqs[i] == seqs]


@dataclass(frozen=True)
class ReadBack:
    """Evicted objects read from the loader for one frame as working state, not yet back in the mapper."""

    seqs: np.ndarray
    """Their sorted sequence numbers (all evicted when read)."""
    objs: list[Obj]
    """Their working state (``objects.from_state``), by sequence number."""
    preds: list[Predicate]
    """The stored live predicates with both ends among them or still evicted."""
    hits: int = 0
    """How many of them came from the cache of evicted objects (``EvictedCache``), not the loader."""


class Eviction:
    """The mapper's eviction policy and its evicted objects: what to read back for a frame, what to evict after.

    Args:
        after_frames: ``EvictionConfig.after_frames``.
        loader: where evicted objects are read back from.
        grid_cell: the stage-1 box grid's cell side (metres).
        block: the stage-2 hash block side (voxels).
        voxel_size: the map's voxel side (metres).
        cache_bytes: ``EvictionConfig.cache_mib`` in bytes (0: no cache of evicted objects).
    """

    def __init__(
        self,
        after_frames: int,
        loader: RegionLoader,
        grid_cell: float,
        block: int,
        voxel_size: float,
        cache_bytes: int = 0,
    ) -> None:
        self.after_frames, self.loader = after_frames, loader
        self.cache = EvictedCache(cache_bytes) if cache_bytes > 0 else None
        """The most recently evicted objects, decoded (``service.mapping.evicted_cache``); None: none kept."""
        self.grid_cell, self.block, self.vs = grid_cell, block, voxel_size
        self.evicted = Summaries()
        self._used: dict[int, int] = {}
        """Frame an object was last read back at (until it is observed after that)."""
        self._every = max(1, after_frames // 4)
        self.reads = 0
        self.read_back = 0
        self.evictions = 0

    def __len__(self) -> int:
        return len(self.evicted)

    # ------------------------------------------------------------------ what a frame needs

    def for_frame(self, prepared: Sequence[Prepared], grid: BoxGrid, objs: dict[int, Obj]) -> np.ndarray:
        """The evicted objects stage 1 or stage 2 may look at in this frame (sorted; read back in one go).

        Stage 1 scores a segment against the objects in the grid cells of its box: the evicted ones there.
        Stage 2 compares the frame's objects with those sharing a voxel block: a segment's object ends up with
        cells of the segment and of the candidate it joins, so the evicted objects whose block range meets the
        block range of the segment's cells or of one of its candidates (in memory and evicted) are read too.
        """
        if not len(self.evicted) or not prepared:
            return _EMPTY
        c, b = self.grid_cell, self.block
        cells_r = grid_ranges(
            np.stack([p.seg.bbox_min for p in prepared]), np.stack([p.seg.bbox_max for p in prepared]), c
        )
        metres = np.concatenate([cells_r[:, :3] * c, (cells_r[:, 3:] + 1) * c], axis=1)
        near = self.evicted.query_each(metres, cells_r, grid=True)
        found = np.unique(np.concatenate(near))
        ranges = [self.evicted.rows_of(found)[:, 6:12].astype(np.int64)]
        mine: set[int] = set()
        for p in prepared:
            cells = np.asarray(p.seg.voxels).reshape(-1, 3)
            if (
                cells.size
            ):  # per axis on a contiguous copy: reductions along the rows are several times slower
                per_axis = np.ascontiguousarray(cells.T)
                ranges.append(np.concatenate([per_axis.min(axis=1) // b, per_axis.max(axis=1) // b])[None])
            mine |= grid.query(p.seg.bbox_min, p.seg.bbox_max)
        held = [objs[s] for s in sorted(mine) if objs[s].blocks.size]
        if held:
            lo, hi = np.stack([o.bmin for o in held]), np.stack([o.bmax for o in held])
            ranges.append(block_ranges(lo, hi, self.vs, b))
        every = np.unique(np.concatenate(ranges), axis=0)
        if not len(every):
            return found
        side = b * self.vs
        metres = np.concatenate([every[:, :3] * side, (every[:, 3:] + 1) * side], axis=1)
        return np.union1d(found, self.evicted.query(metres, every, grid=False))

    def among(self, seqs: Iterable[int]) -> np.ndarray:
        """Those of ``seqs`` that are evicted (sorted)."""
        return self.evicted.among(np.unique(np.fromiter(seqs, dtype=np.int64)))

    # ------------------------------------------------------------------ moving objects

    def fetch(self, seqs: np.ndarray, map_id: str, cap: int) -> ReadBack:
        """Read these evicted objects (sorted sequence numbers) of map ``map_id`` from the loader as working
        state (``cap``: ``MappingConfig.max_voxels``), with the stored predicates whose ends are all evicted;
        changes nothing (so it may run on a read-ahead thread while the mapper does not integrate)."""
        if not seqs.size:
            return ReadBack(seqs, [], [])
        held: list[Obj] = []
        preds: list[Predicate] = []
        rest = seqs
        if self.cache is not None:
            held, preds, rest = self.cache.get(seqs)
        states: list[ObjectState] = []
        if rest.size:
            ids = [object_id(map_id, s) for s in rest.tolist()]
            states, stored = self.loader.load_objects(ids)
            if len(states) != len(ids):
                missing = sorted(set(ids) - {s.id for s in states})
                raise RuntimeError(
                    f"evicted objects {missing[:5]} are not in the store as alive objects: the map's frames must "
                    "be committed before the next is integrated"
                )
            preds = preds + stored
        want = set(seqs.tolist())

        def evicted(oid: str) -> bool:
            seq = object_seq(oid)
            return seq in want or seq in self.evicted

        objs = sorted(
            [*held, *(from_state(st, object_seq(st.id), cap, self.block) for st in states)],
            key=lambda o: o.seq,
        )
        kept = {
            (p.subject, p.predicate, p.object): p for p in preds if evicted(p.subject) and evicted(p.object)
        }
        return ReadBack(seqs, objs, [kept[k] for k in sorted(kept)], len(held))

    def took(self, read: ReadBack, frame_idx: int) -> None:
        """The objects of ``read`` are back in memory: forget their summaries; they count as used at
        ``frame_idx``."""
        self.evicted.remove(read.seqs)
        if self.cache is not None:
            self.cache.take(read.seqs.tolist(), read.hits)
        for s in read.seqs.tolist():
            self._used[s] = frame_idx
        self.reads += 1
        self.read_back += len(read.objs)

    def due(self, frame_idx: int) -> bool:
        """Whether the mapper looks for objects to evict after this frame."""
        return frame_idx % self._every == 0

    def idle(self, o: Obj, frame_idx: int) -> bool:
        """Neither observed nor read back within ``after_frames`` frames."""
        return frame_idx - max(o.last, self._used.get(o.seq, o.last)) >= self.after_frames

    def put(self, objs: Sequence[Obj], left: Sequence[Predicate] = ()) -> None:
        """Keep the summaries of objects the mapper drops from memory (and, with a cache, the objects themselves
        with ``left``, the live predicates that leave memory with them)."""
        if not objs:
            return
        if self.cache is not None:
            self.cache.put(objs, left)
        for o in objs:
            self._used.pop(o.seq, None)
        self.put_boxes(
            [o.seq for o in objs], np.stack([o.bmin for o in objs]), np.stack([o.bmax for o in objs])
        )
        self.evictions += len(objs)

    def put_boxes(self, seqs: Sequence[int], bmin: np.ndarray, bmax: np.ndarray) -> None:
        """Summaries of objects from their boxes alone (also a resumed map's idle objects, never read into
        memory): their cells, and so their blocks, come back exactly from a box (``block_ranges``)."""
        if not len(seqs):
            return
        blocks = block_ranges(bmin, bmax, self.vs, self.block)
        self.evicted.add(np.asarray(seqs), np.asarray(bmin), np.asarray(bmax), blocks, self.grid_cell)

    def ids(self, map_id: str) -> list[str]:
        """The ids of the evicted objects."""
        return [object_id(map_id, s) for s in self.evicted.seqs.tolist()]

    def forget(self, seq: int) -> None:
        """An object retired or merged away: no longer tracked."""
        self._used.pop(seq, None)


def resume_since(config: MappingConfig, last_frame: int | None) -> int | None:
    """With eviction, the first frame whose objects a resumed mapper reads into memory: the others are idle (and
    past the grace periods of the spurious and pruning rules, so decided), so they would be evicted at once.
    None without eviction or for a map without frames."""
    after = config.eviction.after_frames
    if after is None or last_frame is None:
        return None
    prune = config.prune.grace_frames if config.prune.enabled else 0
    return last_frame + 1 - max(after, config.spurious.grace_frames, prune)


def build(
    config: MappingConfig, loader: RegionLoader | None, block: int, voxel_size: float
) -> Eviction | None:
    """The mapper's eviction from its config (None when off).

    Raises:
        InvalidInput: eviction is on without a loader, or with a setting that reads the whole map.
    """
    after = config.eviction.after_frames
    if after is None:
        return None
    if loader is None:
        raise InvalidInput("mapping.eviction.after_frames needs a region loader to read evicted objects back")
    if config.refinement == "full" or config.up == "auto":
        raise InvalidInput(
            'mapping.eviction cannot be used with refinement = "full" or up = "auto": both read every object'
        )
    cache = round(config.eviction.cache_mib * 2**20)
    return Eviction(after, loader, config.stage1.index_cell_m, block, voxel_size, cache)
