"""Incremental association of local graphs with the global map (Section 3.3 of the paper).

``Mapper.integrate`` turns one ``LocalGraph`` into one ``FrameDelta``:

1. **Stage 1, greedy**: each segment is scored against the objects whose boxes share a grid cell with its box
   (affinity = IoU of 3D boxes and cosine of dense features); it joins its best object only above a strict
   threshold, otherwise it becomes a new object. No segment is ever dropped.
2. **Stage 2, active refinement**: the objects created or modified in this frame are compared with the
   objects sharing a voxel block with them (spatial hash), by voxel overlap and feature stability; all merge
   edges go into one union-find, so a chain A-B-C collapses in the frame it appears, except that two
   established objects (``Stage2Config.bridge_min_obs``) are never joined by a fragment overlapping both, nor
   (``cannot_link``) two objects once observed as two segments of one frame. The oldest object of each group
   survives; the others are retired (``retired_frame``, a ``Merge``), never deleted.
3. **Spurious and tentative objects** (seen once and tiny, ``SpuriousConfig``; with ``prune``, seen too few
   times or too small, ``PruneConfig``) not seen again within a grace period are retired without a merge,
   with their reason (``retired_reason``); their observations stay in history.
4. **Predicates** for touching pairs from the configured model; changes become upserts and removals.

All state is a pure function of the ``MapState`` it started from and the local graphs it was fed, so
``Mapper(spec, cfg, store.load_state(map_id))`` continues a map exactly. It lives in memory, except that with
``eviction.after_frames`` objects out of view leave memory and are read back from the store before a frame
could look at them (``service.mapping.eviction``), with the same results. Determinism: every
set is visited in sorted order and ties go to the oldest object.
"""

from __future__ import annotations

import time

import numpy as np

from service.errors import Conflict, InvalidInput
from service.ids import object_id, object_seq
from service.mapping import cannot_link as cl
from service.mapping import geometry as geo
from service.mapping.config import MappingConfig, RulesPredicateConfig
from service.mapping.describe import describe
from service.mapping.eviction import Eviction, IdleBoxes, ReadBack, RegionLoader
from service.mapping.eviction import build as build_eviction
from service.mapping.index import BoxGrid, VoxelHash
from service.mapping.labels import Vocabulary
from service.mapping.objects import (
    LivePredicates,
    frame_info,
    from_state,
    merge_groups,
    prepare,
    refresh,
    retire_reason,
    segment_records,
    tentative,
)
from service.mapping.objects import Obj as _Obj
from service.mapping.objects import Prepared as _Prepared
from service.mapping.objects import fit as _fit
from service.mapping.objects import merge_overlap as _merge_overlap
from service.mapping.predicate_stage import candidate_pairs, settle
from service.mapping.predicates import build_predicate_model
from service.mapping.predicates.base import PredicateContext, PredicateModel
from service.mapping.readahead import ReadAhead
from service.mapping.up_axis import UpTracker, object_clouds
from service.records import (
    FrameDelta,
    LocalGraph,
    MapSpec,
    MapState,
    Merge,
    ObjectDescription,
    ObjectState,
    Predicate,
)


class Mapper:
    """The mapping backend of one map: stage 1, stage 2, retirement rules and predicates, frame by frame."""

    def __init__(
        self,
        spec: MapSpec,
        config: MappingConfig | None = None,
        state: MapState | None = None,
        *,
        predicate_model: PredicateModel | None = None,
        vocabulary: Vocabulary | None = None,
        loader: RegionLoader | None = None,
        idle: IdleBoxes | None = None,
    ) -> None:
        self.spec = spec
        self.vocabulary = vocabulary
        """The map's labels and their embeddings: every alive object a frame writes is labelled against them."""
        self.config = config or MappingConfig()
        self._vs = float(spec.voxel_size)
        if not self._vs > 0:
            raise InvalidInput(f"map {spec.map_id}: voxel_size must be > 0, got {spec.voxel_size}")
        self._block = max(1, round(self.config.stage2.hash_cell_m / self._vs))
        self._objs: dict[int, _Obj] = {}
        self._grid = BoxGrid(self.config.stage1.index_cell_m)
        self._hash = VoxelHash()
        self._tentative: set[int] = set()
        """Objects a retirement rule may still retire (``objects.tentative``): never evicted."""
        self._live = LivePredicates()
        self._next_seq = 0
        self._last_frame: int | None = None
        self._frame_vox: list[_Obj] = []
        self._model = (
            predicate_model if predicate_model is not None else build_predicate_model(self.config.predicates)
        )
        self._upt = UpTracker(self.config.up, None if state is None else state.up)
        self._ev = build_eviction(self.config, loader, self._block, self._vs)
        """Objects out of view leave memory (``service.mapping.eviction``); None: all stay."""
        self.read_ahead = ReadAhead(self._ev, self._prepare, spec.map_id, self.config.max_voxels)
        """The work begun by ``prefetch`` (``taken``: how often an integration took it)."""
        if state is not None:
            self._load(state)
            if self._ev is not None and self._last_frame is not None:
                self._evict(self._last_frame, force=True)
        if idle is not None and idle.ids:  # a resumed map's objects out of view, never read in
            if self._ev is None:
                raise InvalidInput(f"map {spec.map_id}: idle objects given to a mapper without eviction")
            self._ev.put_boxes([object_seq(i) for i in idle.ids], idle.bbox_min, idle.bbox_max)

    # ------------------------------------------------------------------ state

    def _load(self, state: MapState) -> None:
        if state.spec.map_id != self.spec.map_id:
            raise InvalidInput(
                f"state of map {state.spec.map_id!r} given to the mapper of map {self.spec.map_id!r}"
            )
        self._next_seq = int(state.next_object_seq)
        self._last_frame = state.last_frame
        for st in sorted(state.objects, key=lambda o: object_seq(o.id)):
            if st.retired_frame is not None:
                continue
            seq = object_seq(st.id)
            o = from_state(st, seq, self.config.max_voxels, self._block)
            self._objs[seq] = o
            self._index(o)
            self._next_seq = max(self._next_seq, seq + 1)
        for p in state.predicates:
            self._live.add(p)

    def state(self) -> MapState:
        """The working state, equal to what the store's ``load_state`` returns after this mapper's commits
        (evicted objects and their predicates as the region loader gives them back, not read into memory)."""
        objects = {s: o.to_state() for s, o in self._objs.items()}
        preds = dict(self._live.by_key)
        if self._ev is not None and len(self._ev):
            states, more = self._ev.loader.load_objects(self._ev.ids(self.spec.map_id))
            objects.update((object_seq(o.id), o) for o in states)
            preds.update(((p.subject, p.predicate, p.object), p) for p in more)
        return MapState(
            spec=self.spec,
            last_frame=self._last_frame,
            objects=tuple(objects[s] for s in sorted(objects)),
            predicates=tuple(preds[k] for k in sorted(preds)),
            next_object_seq=self._next_seq,
            up=self._upt.stored,
        )

    @property
    def n_objects(self) -> int:
        """Alive objects in the map (evicted ones included)."""
        return len(self._objs) + (len(self._ev) if self._ev is not None else 0)

    @property
    def n_in_memory(self) -> int:
        """Alive objects held in memory (all of them without eviction)."""
        return len(self._objs)

    @property
    def eviction(self) -> Eviction | None:
        """The eviction of objects out of view, with its counts (None when off)."""
        return self._ev

    def prefetch(self, local: LocalGraph) -> None:
        """Begin the next integration, of ``local``, on a thread beside the caller's commit (``readahead``)."""
        self.read_ahead.start(local, self._grid, self._objs)

    def _take_back(self, read: ReadBack | None, frame_idx: int) -> None:
        """Evicted objects read from the loader back into memory, with their predicates."""
        if self._ev is None or read is None or not read.seqs.size:
            return
        self._ev.took(read, frame_idx)
        for o in read.objs:
            self._objs[o.seq] = o
            self._index(o)
        for p in read.preds:
            if (p.subject, p.predicate, p.object) not in self._live.by_key:
                self._live.add(p)

    def _evict(self, frame_idx: int, *, force: bool = False) -> None:
        """Objects idle for ``eviction.after_frames`` frames leave memory (never a tentative one, which a rule
        may still retire); a predicate leaves with the last of its two ends."""
        ev = self._ev
        if ev is None or not (force or ev.due(frame_idx)):
            return
        gone = [o for s, o in self._objs.items() if s not in self._tentative and ev.idle(o, frame_idx)]
        for o in gone:
            self._unindex(o)
            del self._objs[o.seq]
        left = []
        for o in gone:
            for k in list(self._live.of(o.id)):
                if object_seq(k[2] if k[0] == o.id else k[0]) not in self._objs:
                    left.append(self._live.by_key[k])
                    self._live.remove(k)
        ev.put(gone, left)

    @property
    def last_frame(self) -> int | None:
        """Index of the last integrated frame."""
        return self._last_frame

    # -------------------------------------------------------------- geometry

    def _refresh_geometry(self, o: _Obj) -> None:
        self._refresh_many([o])

    def _refresh_many(self, objs: list[_Obj]) -> None:
        """Box, centroid, descriptor, thinning level and hash blocks of objects whose voxels changed
        (``objects.refresh``)."""
        refresh(objs, self._vs, self.config.max_voxels, self._block, self._frame_vox)

    def _index(self, o: _Obj) -> None:
        self._grid.insert(o.seq, o.bmin, o.bmax)
        self._hash.insert(o.seq, o.blocks)
        if tentative(o, self.config.spurious, self.config.prune):
            self._tentative.add(o.seq)
        else:
            self._tentative.discard(o.seq)

    def _unindex(self, o: _Obj) -> None:
        self._grid.remove(o.seq)
        self._hash.remove(o.seq)
        self._tentative.discard(o.seq)
        if self._ev is not None:
            self._ev.forget(o.seq)

    def _add_keys(self, o: _Obj, keys: np.ndarray, level: int) -> None:
        lv = max(o.level, level)
        mine = geo.thin(o.keys, lv) if lv > o.level else o.keys
        theirs = geo.thin(keys, lv) if lv > level else keys
        union, added = geo.union_added(mine, theirs)
        merged, level = geo.cap_keys(union, lv, self.config.max_voxels)
        if merged is not union or mine is not o.keys:
            o.set_keys(merged)  # thinned: recomputed from the whole set
        elif added.size:
            o.set_keys(merged, added)
        # else: the same set as before (kept as it is)
        # Provisional until _refresh_geometry derives it from the set itself (what a resumed map would see).
        o.level = level

    # ------------------------------------------------------------- integrate

    def _prepare(self, local: LocalGraph) -> list[_Prepared]:
        return prepare(local, self.spec, self.config.stage1.fit_sample)

    def _stage1(self, prepared: list[_Prepared]) -> list[int | None]:
        """Best existing object per segment, or None: the affinity matrix against the map before this frame.

        Greedy one-to-one: pairs are taken in decreasing affinity, each object at most once per frame, since
        two segments of one frame are two things (the segmenter separated them); a segment whose objects are
        all taken by better pairs becomes a new object, and stage 2 merges it back if it is a duplicate.
        """
        c = self.config.stage1
        pairs: list[tuple[float, int, int]] = []
        cands = [sorted(self._grid.query(p.seg.bbox_min, p.seg.bbox_max)) for p in prepared]
        counts = [len(x) for x in cands]
        objs = [self._objs[s] for x in cands for s in x]
        if not objs:
            return [None] * len(prepared)
        # Box IoU of every (segment, candidate) pair in one pass (elementwise, so the same values per pair).
        at = np.repeat(np.arange(len(prepared)), counts)
        iou_all = geo.box_iou_pairs(
            np.stack([p.seg.bbox_min.astype(np.float32) for p in prepared])[at],
            np.stack([p.seg.bbox_max.astype(np.float32) for p in prepared])[at],
            np.stack([o.bmin for o in objs]),
            np.stack([o.bmax for o in objs]),
        )
        start = 0
        for j, p in enumerate(prepared):
            n = counts[j]
            if not n:
                continue
            mine, iou = objs[start : start + n], iou_all[start : start + n]
            start += n
            cos = np.stack([o.dense for o in mine]) @ p.dense
            ok = (iou >= c.min_iou) & (iou > 0) & (cos >= c.min_cosine)
            if c.geometry == "fit":
                g = np.zeros(n)
                for k in np.flatnonzero(ok):
                    g[k] = _fit(p.sample, mine[k].keys)
                ok &= g >= c.min_fit
            else:
                g = iou
            aff = c.iou_weight * g + (1.0 - c.iou_weight) * cos
            ok &= aff >= c.threshold
            pairs.extend((float(aff[k]), j, cands[j][k]) for k in np.flatnonzero(ok))
        matches: list[int | None] = [None] * len(prepared)
        taken: set[int] = set()
        # Highest affinity first; ties go to the earlier segment, then to the oldest object.
        for _, j, s in sorted(pairs, key=lambda t: (-t[0], t[1], t[2])):
            if matches[j] is None and s not in taken:
                matches[j] = s
                taken.add(s)
        return matches

    def _new_object(self, p: _Prepared, frame_idx: int) -> _Obj:
        seq = self._next_seq
        self._next_seq += 1
        o = _Obj(seq, object_id(self.spec.map_id, seq))
        o.first = o.last = frame_idx
        o.n_obs = 1
        o.weight = p.weight
        o.dense = p.dense.copy()
        o.semantic = geo.normalise(p.seg.semantic)
        o.set_keys(geo.cap_keys(p.keys, 0, self.config.max_voxels)[0])
        o.level = geo.level_of(o.keys, self.config.max_voxels)
        cl.seen(o, self.config.stage2, frame_idx, self._last_frame)
        self._objs[seq] = o
        return o

    def _observe(self, o: _Obj, p: _Prepared, frame_idx: int) -> None:
        w = p.weight
        o.dense = geo.normalise(o.dense * np.float32(o.weight) + np.float32(w) * p.dense)
        o.semantic = geo.normalise(
            o.semantic * np.float32(o.weight) + np.float32(w) * geo.normalise(p.seg.semantic)
        )
        o.weight = o.weight + w
        o.n_obs += 1
        o.last = max(o.last, frame_idx)
        cl.seen(o, self.config.stage2, frame_idx, self._last_frame)
        self._add_keys(o, p.keys, 0)

    def _absorb(self, into: _Obj, o: _Obj) -> None:
        into.absorb_features(o)
        if into.observed is not None or o.observed is not None:
            into.observed = cl.union(into.observed, o.observed, self.config.stage2.cannot_link_runs)
        self._add_keys(into, o.keys, o.level)

    def _merge_edges(self, active: list[int]) -> list[tuple[int, int, float]]:
        """Triples (a, b, overlap), a < b, of alive objects that stage 2 wants merged; each pair tested once."""
        c = self.config.stage2
        seen: set[tuple[int, int]] = set()
        edges = []
        for a in active:
            oa = self._objs[a]
            for b in sorted(self._hash.neighbours(a)):
                pair = (a, b) if a < b else (b, a)
                if pair in seen:
                    continue
                seen.add(pair)
                ob = self._objs[b]
                if float(oa.dense @ ob.dense) < c.min_cosine:
                    continue
                ov = _merge_overlap(oa, ob, c.min_overlap, c.min_near, self.config.stage1.fit_sample)
                if ov is not None:
                    edges.append((*pair, ov))
        return edges

    def integrate(self, local: LocalGraph) -> FrameDelta:
        """Associate one frame's local graph with the map and return the change to commit.

        Raises:
            Conflict: the frame index is not after the last integrated frame.
            InvalidInput: a segment's features do not have the map's dimensions.
        """
        frame_idx = int(local.frame_idx)
        if self._last_frame is not None and frame_idx <= self._last_frame:
            raise Conflict(
                f"map {self.spec.map_id}: frame {frame_idx} is not after the last integrated frame {self._last_frame}"
            )
        t0 = time.perf_counter()
        prepared, read = self.read_ahead.begin(local, self._grid, self._objs)  # done ahead if it was
        self._take_back(read, frame_idx)  # what stage 1 or stage 2 may look at
        created, modified, seg_obj = self._assign(prepared, self._stage1(prepared), frame_idx)
        t1 = time.perf_counter()
        retired: dict[int, ObjectState] = {}
        merges, survivor = self._merge(
            self._active(frame_idx, created, modified), frame_idx, retired, modified
        )
        t2 = time.perf_counter()
        self._retire_tentative(frame_idx, retired)
        final_obj = [survivor.get(s, s) for s in seg_obj]
        # An object created in this frame and merged away is still "created" (its id appears in history).
        touched = sorted((modified.union(created) - set(retired)) & set(self._objs))
        states: dict[int, ObjectState] = {s: self._objs[s].to_state() for s in touched}
        states.update(retired)
        preds_up, preds_removed = self._predicates(
            local, final_obj, {st.id for st in retired.values()}, states
        )
        t3 = time.perf_counter()
        descriptions = self._describe(local, [states[s] for s in sorted(states)])
        t4 = time.perf_counter()
        segments = segment_records(self.spec.map_id, frame_idx, prepared, seg_obj)
        self._end_frame(frame_idx)
        return FrameDelta(
            frame=frame_info(local),
            segments=segments,
            created=tuple(object_id(self.spec.map_id, s) for s in created),
            objects=tuple(states[s] for s in sorted(states)),
            merges=tuple(merges),
            predicates=preds_up,
            predicates_removed=preds_removed,
            descriptions=descriptions,
            up=self._upt.take(frame_idx),
            timings_ms=(
                *local.timings_ms,
                ("stage1", (t1 - t0) * 1e3),
                ("stage2", (t2 - t1) * 1e3),
                ("predicates", (t3 - t2) * 1e3),
                ("describe", (t4 - t3) * 1e3),
            ),
        )

    def _assign(
        self, prepared: list[_Prepared], matches: list[int | None], frame_idx: int
    ) -> tuple[list[int], set[int], list[int]]:
        """Stage 1's updates in segment order: a new object or an observation of the matched one.

        Returns the created and the modified objects' sequence numbers and each segment's object.
        """
        created: list[int] = []
        modified: set[int] = set()
        seg_obj: list[int] = []
        for p, m in zip(prepared, matches, strict=True):
            if m is None:
                o = self._new_object(p, frame_idx)
                created.append(o.seq)
            else:
                o = self._objs[m]
                self._observe(o, p, frame_idx)
                modified.add(o.seq)
            seg_obj.append(o.seq)
        changed = [self._objs[s] for s in sorted(modified.union(created))]
        self._refresh_many(changed)
        for o in changed:
            self._index(o)
        return created, modified, seg_obj

    def _active(self, frame_idx: int, created: list[int], modified: set[int]) -> list[int]:
        """The objects stage 2 compares with their spatial neighbours: this frame's new and modified ones
        (``active``), or the whole map every ``full_every`` frames (the ``full`` baseline)."""
        mode = self.config.refinement
        if mode == "active":
            return sorted(modified.union(created))
        if mode == "full":
            every = self.config.stage2.full_every
            prev = self._last_frame
            if prev is None or frame_idx // every > prev // every:
                return sorted(self._objs)
        return []

    def _merge(
        self,
        active: list[int],
        frame_idx: int,
        retired: dict[int, ObjectState],
        modified: set[int],
    ) -> tuple[list[Merge], dict[int, int]]:
        """Stage 2: merge each group of duplicates into its oldest object (never two objects once observed as
        two segments of one frame, with ``cannot_link``); the others are retired.

        Returns the merges and, per absorbed object, the survivor; ``retired`` and ``modified`` are updated.
        """
        merges: list[Merge] = []
        survivor: dict[int, int] = {}
        if not active:
            return merges, survivor
        c, edges = self.config.stage2, self._merge_edges(active)
        groups = merge_groups(
            edges, lambda s: self._objs[s].n_obs, c.bridge_min_obs, cl.runs_of(c, self._objs)
        )
        for root, members in groups.items():
            if len(members) < 2:
                continue
            into = self._objs[root]
            for s in members[1:]:
                o = self._objs[s]
                self._absorb(into, o)
                self._unindex(o)
                del self._objs[s]
                retired[s] = o.to_state(retired=frame_idx, reason="merged")
                merges.append(Merge(absorbed=o.id, into=into.id))
                survivor[s] = root
            self._refresh_geometry(into)
            self._index(into)
            modified.add(root)
        return merges, survivor

    def _retire_tentative(self, frame_idx: int, retired: dict[int, ObjectState]) -> None:
        """Tentative objects not seen again within their rule's grace period are retired with its reason
        (``objects.retire_reason``): their predicates are retired with them (``_predicates``)."""
        sp, pr = self.config.spurious, self.config.prune
        for s in sorted(self._tentative):
            o = self._objs[s]
            why = retire_reason(o, frame_idx, sp, pr)
            if why is not None:
                self._unindex(o)
                del self._objs[s]
                retired[s] = o.to_state(retired=frame_idx, reason=why)

    def _end_frame(self, frame_idx: int) -> None:
        self._last_frame = frame_idx
        for o in self._frame_vox:
            o.vox = None
        self._frame_vox.clear()
        self._evict(frame_idx)

    # ------------------------------------------------------------ predicates

    def _predicates(
        self,
        local: LocalGraph,
        final_obj: list[int],
        gone_ids: set[str],
        states: dict[int, ObjectState],
    ) -> tuple[tuple[Predicate, ...], tuple[tuple[str, str, str], ...]]:
        removed: set[tuple[str, str, str]] = {k for g in gone_ids for k in self._live.of(g)}
        pairs = candidate_pairs(local.touching, final_obj, self._objs, self.config.touch_padding)
        upserts: list[Predicate] = []
        if pairs:
            pair_ids = sorted((self._objs[a].id, self._objs[b].id, a, b) for a, b in pairs)
            involved = {a for a, b in pairs} | {b for a, b in pairs}
            id_to_seq = {self._objs[s].id: s for s in involved}
            # Through the per-object index: the cost follows the objects of this frame, not the map.
            near = {k for oid in id_to_seq for k in self._live.of(oid)} - removed
            live = [self._live.by_key[k] for k in sorted(near)]
            for p in live:
                for oid in (p.subject, p.object):
                    if oid not in id_to_seq:
                        id_to_seq[oid] = object_seq(oid)
            if self._ev is not None:  # the ends of those predicates that are evicted
                self._take_back(self.read_ahead.read(id_to_seq.values()), local.frame_idx)
            objects = []
            for s in sorted(id_to_seq.values()):
                if s in states and states[s].retired_frame is None:
                    objects.append(states[s])
                elif s in self._objs:
                    objects.append(self._objs[s].to_state())
            # The keys the states' voxels were unpacked from (the rules need not pack them again).
            keys = {o.id: self._objs[object_seq(o.id)].keys for o in objects}
            ctx = PredicateContext(
                frame_idx=int(local.frame_idx),
                local=local,
                segment_objects=tuple(
                    self._objs[s].id if s in self._objs else object_id(self.spec.map_id, s) for s in final_obj
                ),
                pairs=tuple((x[0], x[1]) for x in pair_ids),
                objects=tuple(objects),
                live=tuple(p for p in live if p.subject in id_to_seq and p.object in id_to_seq),
                voxel_size=self._vs,
                up=self._up_axis(local),
                keys=keys,
            )
            wanted = {frozenset((x[0], x[1])) for x in pair_ids}
            upserts, removed = settle(self._model.predict(ctx), wanted, near, removed)
        for k in removed:
            self._live.remove(k)
        for p in upserts:
            self._live.add(p)
        return tuple(upserts), tuple(sorted(removed))

    def _describe(self, local: LocalGraph, states: list[ObjectState]) -> tuple[ObjectDescription, ...]:
        """Labels, kind and size of the alive objects among ``states`` (``service.mapping.describe``).

        With ``up = "auto"`` the predicates' latest estimate is used (or the camera's up before the first), so
        describing never moves the estimate the predicates see.
        """
        T = np.asarray(local.T_world_cam, dtype=np.float64)
        up = self._upt.without_estimate(T)
        rules = self.config.predicates
        return describe(
            [st for st in states if st.retired_frame is None],
            vocabulary=self.vocabulary,
            voxel_size=self._vs,
            up=up,
            camera=T[:3, 3],
            rules=rules if isinstance(rules, RulesPredicateConfig) else RulesPredicateConfig(),
        )

    @property
    def up(self) -> tuple[float, float, float] | None:
        """The up axis the predicates are measured along (configured, or the latest estimate)."""
        return self._upt.current

    def _up_axis(self, local: LocalGraph) -> tuple[float, float, float]:
        """The configured up axis, or with ``up = "auto"`` the estimate, refreshed every few frames."""
        clouds = object_clouds(self._objs.values(), self._vs)
        return self._upt.at(int(local.frame_idx), np.asarray(local.T_world_cam), clouds)
