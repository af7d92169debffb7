"""``ssg bench mapping``: backend latency as the map grows, worker memory, association quality per mode.

Latency: synthetic local graphs of about 30 segments (two thirds re-observations, some fragmented, one
third new objects) are integrated while the map grows to the requested sizes; each frame is timed for
association + refinement + predicates and, with a store, the commit. Memory: the process RSS growth per
1,000 objects, and its peak (with ``mapping.eviction``, objects out of view leave memory: the timed frames look
at random spots of the map, so each reads back the objects there, the worst case of a view returning to a
region, or follow a camera walking through the map, ``VIEWS``). Quality: a generated sequence through a perception preset once, then the mapper in each
refinement mode (greedy only, active refinement, periodic full-map merge), scored with ``service.eval``.
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.mapping.config import MappingConfig
from service.mapping.eviction import MemoryLoader, StoreLoader
from service.mapping.mapper import Mapper
from service.mapping.synthetic import SyntheticScene
from service.records import FrameDelta, LocalGraph, MapSpec
from service.store.indexer import EmbeddingIndexer


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _peak_rss_mb() -> float:
    """The process's peak RSS so far (``ru_maxrss``, KiB on Linux)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10


class _Lazy:
    """A read-only sequence whose items are made on demand from their index (``make(i)``), ``len`` of them."""

    def __init__(self, make: Callable[[int], Any], size: Callable[[], int]) -> None:
        self._make, self._size = make, size

    def __len__(self) -> int:
        return self._size()

    def __getitem__(self, i: int) -> Any:
        return self._make(i)


class LeanScene(SyntheticScene):
    """``SyntheticScene`` holding only its boxes (an (N, 6) array): each object's features are made from its
    index when a frame observes it, so the benchmark's own scene does not count as worker memory."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self._seed = int(kw.get("seed", 0))
        self._box = np.zeros((0, 6))
        self._n = 0
        self.boxes = _Lazy(lambda i: (self._box[i, :3], self._box[i, 3:]), lambda: self._n)  # type: ignore[assignment]
        self.dense = _Lazy(lambda i: self._feature(i, 0, self.dense_dim), lambda: self._n)  # type: ignore[assignment]
        self.semantic = _Lazy(lambda i: self._feature(i, 1, self.semantic_dim), lambda: self._n)  # type: ignore[assignment]

    def _feature(self, i: int, kind: int, dim: int) -> np.ndarray:
        v = np.random.default_rng([self._seed, i, kind]).standard_normal(dim).astype(np.float32)
        return v / np.float32(np.linalg.norm(v))

    def _new(self, bmin: np.ndarray, bmax: np.ndarray) -> int:
        if self._n == len(self._box):
            self._box = np.concatenate([self._box, np.zeros((max(1024, self._n), 6))])
        self._box[self._n] = np.concatenate([bmin, bmax])
        self._n += 1
        return self._n - 1

    def neighbourhood(self, n: int, rng: np.random.Generator | None = None) -> list[int]:
        rng = self._rng if rng is None else rng
        return self.nearest(self._box[int(rng.integers(self._n)), :2], n)

    def nearest(self, xy: np.ndarray, n: int) -> list[int]:
        """The ``n`` objects whose lowest corner is nearest to the point ``xy`` (what a camera there sees)."""
        d = np.linalg.norm(self._box[: self._n, :2] - np.asarray(xy, np.float64), axis=1)
        return sorted(np.argsort(d, kind="stable")[:n].tolist())


VIEWS = ("random", "walk")
"""Where the timed frames of ``latency`` look: ``random``, each at a random spot of the map (with eviction every
frame reads back the objects there: the worst case of a view returning); ``walk``, along a camera path through
the map (``WALK_STEP_M`` a frame around a loop that closes with the last timed frame, so the view keeps moving
into objects out of memory and at the end comes back to where it began, after those were evicted)."""
WALK_STEP_M = 0.2
"""How far the walking camera moves between two timed frames (metres): a keyframe every 0.2 m."""


@dataclass
class LatencyPoint:
    """Per-frame latency while the map had about ``objects`` objects."""

    objects: int
    frames: int
    segments_per_frame: float
    mapping_p50_ms: float
    mapping_p95_ms: float
    mapping_cpu_p50_ms: float
    """Process CPU time of the same work: what the frame costs on an uncontended core."""
    mapping_cpu_p95_ms: float
    commit_p50_ms: float | None
    commit_p95_ms: float | None
    total_p50_ms: float
    total_p95_ms: float
    rss_mb: float
    peak_rss_mb: float = 0.0
    """The process's peak RSS from its start to the end of this size's timed frames."""
    in_memory: int = 0
    """Objects the mapper held in memory (all of them without eviction)."""
    eviction_after: int | None = None
    """``mapping.eviction.after_frames`` of the run (None: everything in memory)."""
    read_back_per_frame: float = 0.0
    """Evicted objects read back per timed frame (from the store or the cache of evicted objects)."""
    cache_hits_per_frame: float = 0.0
    """Of those, the ones the cache of evicted objects gave (``EvictionConfig.cache_mib``)."""
    cache_mib: float = 0.0
    """What the cache held at the end of the timed frames (MiB)."""
    backend_cpu_p50_ms: float = 0.0
    """Process CPU time of the mapping and the commit (the client's side of it) together, with a read-ahead
    thread's wherever it ran: what the backend costs this process a frame, read-back included."""
    backend_cpu_p95_ms: float = 0.0
    read_ahead_frames: int = 0
    """Timed frames whose start (prepared segments, evicted objects read back) ran ahead, beside the commit of
    the frame before (``Mapper.prefetch``)."""
    stage_p50_ms: dict[str, float] = field(default_factory=dict)
    commit_stage_p50_ms: dict[str, float] = field(default_factory=dict)
    """The commit's parts (``CommitResult.timings_ms``): plan (client), statements, commit (server)."""
    commit_stage_p95_ms: dict[str, float] = field(default_factory=dict)
    index_passes: int = 0
    """Transactions of the background ``EmbeddingIndexer`` during the timed frames (the vector index's copies of
    the embeddings the commits queued; off the commit path, but sharing the CPU with it)."""
    index_pass_p50_ms: float | None = None
    index_objects_per_pass: float | None = None
    full_merge_ms: float | None = None
    """One whole-map merge pass (``refinement = "full"``, the baseline) on a copy of the map at this size;
    the baseline runs it every ``stage2.full_every`` frames, active refinement runs ``stage2`` every frame."""


def latency(
    sizes: Sequence[int],
    *,
    segments: int = 30,
    timed_frames: int = 60,
    store: Any = None,
    map_id: str = "bench-mapping",
    dense_dim: int = 384,
    semantic_dim: int = 384,
    voxel_size: float = 0.05,
    seed: int = 0,
    config: MappingConfig | None = None,
    full_merge: bool = True,
    views: str = "random",
) -> tuple[list[LatencyPoint], float]:
    """Grow a map to each size in ``sizes`` and time ``timed_frames`` frames there.

    Growth frames (100 new objects each, not timed) fill the map between sizes; timed frames see
    ``segments`` segments: 20 re-observations near one spot (a third split in two fragments) and 10 new
    objects. With ``config.eviction`` the evicted objects are read back from ``store`` (from the deltas kept in
    memory without a store). ``full_merge``: also time one whole-map merge pass on a copy at each size (never
    with eviction: it reads the whole map). With ``config.eviction.read_ahead`` each timed frame's start runs
    beside the commit of the frame before (``Mapper.prefetch``), as in the worker when perception is ahead of the
    backend. ``views``: where the timed frames look (``VIEWS``). Returns the points and the RSS growth in MiB per
    1,000 objects.
    """
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
    cfg = config or MappingConfig()
    spec = MapSpec(map_id, "synthetic", semantic_dim, dense_dim, voxel_size, "bench")
    if store is not None:
        store.apply_schema(semantic_dim)
        store.ensure_map(spec)
    # The background indexer of the vector index's copies, as the worker runs it.
    indexer = EmbeddingIndexer(store, map_id) if store is not None else None
    with indexer if indexer is not None else contextlib.nullcontext():
        run = _LatencyRun(spec, cfg, store, indexer, seed)
        run.views = views
        run.full_merge = full_merge and cfg.eviction.after_frames is None
        gc.collect()
        rss0, n0 = _rss_mb(), 0
        points = [run.point(target, segments, timed_frames) for target in sorted(sizes)]
        n1 = points[-1].objects if points else run.mapper.n_objects
        # From the RSS read before the last size's full-merge copy (the copy at the previous size is freed).
        per_k = ((points[-1].rss_mb if points else _rss_mb()) - rss0) / max(n1 - n0, 1) * 1000.0
        return points, per_k


class _LatencyRun:
    """One growing map of ``latency``: its mapper, synthetic scene and store, frame by frame."""

    def __init__(
        self,
        spec: MapSpec,
        cfg: MappingConfig,
        store: Any,
        indexer: EmbeddingIndexer | None,
        seed: int,
    ) -> None:
        self.spec, self.cfg, self.store, self.indexer = spec, cfg, store, indexer
        self.memory = MemoryLoader() if store is None and cfg.eviction.after_frames is not None else None
        loader = self.memory if store is None else StoreLoader(store, spec.map_id)
        self.mapper = Mapper(spec, cfg, loader=loader)
        self.full_merge = True
        self.read_ahead = cfg.eviction.read_ahead
        self.scene = LeanScene(
            dense_dim=spec.dense_dim,
            semantic_dim=spec.semantic_dim,
            voxel_size=spec.voxel_size,
            seed=seed,
            row=120,
        )
        self.rng = np.random.default_rng(seed)
        self.frame = 0
        self.commit_parts: dict[str, list[float]] = {}
        self.views = "random"
        self._walk: tuple[np.ndarray, float, int] | None = None
        """The walk's loop (``VIEWS``): its centre, radius, and the timed frames it takes."""

    def commit(self, delta: FrameDelta) -> float:
        """Commit ``delta`` (when there is a store); its milliseconds."""
        if self.store is None:
            if self.memory is not None:
                self.memory.apply(delta)
            return 0.0
        t = time.perf_counter()
        result = self.store.commit_frame(self.spec.map_id, delta)
        ms = (time.perf_counter() - t) * 1e3
        for k, v in result.timings_ms:
            self.commit_parts.setdefault(k, []).append(v)
        if self.indexer is not None:
            self.indexer.queued(result.embeddings_queued)
        return ms

    def _timed_graph(self, frame_idx: int, segments: int, k: int = 0) -> LocalGraph:
        """Timed frame ``k``: two thirds of ``segments`` seen again (around a random spot, or where the walk is),
        the rest new objects."""
        if self._walk is None:
            seen = self.scene.neighbourhood(segments * 2 // 3, self.rng)
        else:
            centre, radius, n = self._walk
            a = 2.0 * np.pi * k / n
            seen = self.scene.nearest(centre + radius * np.array([np.cos(a), np.sin(a)]), segments * 2 // 3)
        new = self.scene.add_objects(segments - len(seen) - 3)
        return self.scene.observe(frame_idx, seen + new, split_prob=0.15, rng=self.rng)

    def point(self, target: int, segments: int, timed_frames: int) -> LatencyPoint:
        """Grow the map to about ``target`` objects (untimed), then time ``timed_frames`` frames."""
        mapper, scene, rng = self.mapper, self.scene, self.rng
        while mapper.n_objects < target - 10 * timed_frames // 2:
            new = scene.add_objects(min(100, target - mapper.n_objects))
            self.commit(mapper.integrate(scene.observe(self.frame, new, split_prob=0.0, rng=rng)))
            self.frame += 1
        maps, cpus, commits, nseg, totals = [], [], [], [], []
        stages: dict[str, list[float]] = {}
        self.commit_parts.clear()
        passes0 = len(self.indexer.passes) if self.indexer is not None else 0
        ev = mapper.eviction
        read0, taken0 = (ev.read_back if ev is not None else 0), mapper.read_ahead.taken
        cache = getattr(ev, "cache", None)
        hits0 = cache.hits if cache is not None else 0
        if self.views == "walk":  # a loop of timed_frames steps through a random spot of the map
            radius = WALK_STEP_M * timed_frames / (2.0 * np.pi)
            start = np.asarray(scene.boxes[int(rng.integers(len(scene.boxes)))][0][:2], np.float64)
            self._walk = (start - np.array([radius, 0.0]), radius, timed_frames)
        graph = self._timed_graph(self.frame, segments)
        for k in range(timed_frames):
            t0, c0 = time.perf_counter(), time.process_time()
            delta = mapper.integrate(graph)
            ms = (time.perf_counter() - t0) * 1e3
            cpu = (time.process_time() - c0) * 1e3
            if self.read_ahead:
                stages.setdefault("read_ahead_wait", []).append(mapper.read_ahead.last_wait_ms)
            # The next frame's perception is done by now (a backend slower than perception): its start runs
            # while this frame commits, as in the worker; the call counts as this frame's mapping.
            g0 = time.process_time()
            after = self._timed_graph(self.frame + 1, segments, k + 1) if k + 1 < timed_frames else None
            made = time.process_time() - g0
            if after is not None and self.read_ahead:
                t1, c1 = time.perf_counter(), time.process_time()
                mapper.prefetch(after)
                ms += (time.perf_counter() - t1) * 1e3
                cpu += (time.process_time() - c1) * 1e3
            maps.append(ms)
            cpus.append(cpu)
            commits.append(self.commit(delta))
            totals.append((time.process_time() - c0 - made) * 1e3)
            nseg.append(len(graph.segments))
            for key, v in delta.timings_ms:
                stages.setdefault(key, []).append(v)
            self.frame += 1
            if after is not None:
                graph = after
        gc.collect()
        rss = _rss_mb()  # before the full-merge copy below, which would count as the worker's memory
        point = self._point(maps, cpus, commits, nseg, stages, rss, timed_frames)
        point.backend_cpu_p50_ms = float(np.percentile(totals, 50))
        point.backend_cpu_p95_ms = float(np.percentile(totals, 95))
        point.peak_rss_mb = _peak_rss_mb()
        point.in_memory = mapper.n_in_memory
        point.eviction_after = self.cfg.eviction.after_frames
        point.read_back_per_frame = ((ev.read_back - read0) / timed_frames) if ev is not None else 0.0
        if cache is not None:
            point.cache_hits_per_frame = (cache.hits - hits0) / timed_frames
            point.cache_mib = cache.bytes / 2**20
        point.read_ahead_frames = mapper.read_ahead.taken - taken0
        if self.indexer is not None:
            passes = self.indexer.passes[passes0:]
            point.index_passes = len(passes)
            if passes:
                point.index_pass_p50_ms = float(np.percentile([ms for ms, _ in passes], 50))
                point.index_objects_per_pass = float(np.mean([n for _, n in passes]))
        if self.full_merge:
            point.full_merge_ms = _full_merge_ms(self.spec, self.cfg, mapper, graph)
        return point

    def _point(
        self,
        maps: list[float],
        cpus: list[float],
        commits: list[float],
        nseg: list[int],
        stages: dict[str, list[float]],
        rss: float,
        timed_frames: int,
    ) -> LatencyPoint:
        total = np.asarray(maps) + np.asarray(commits)
        stored = self.store is not None
        parts = self.commit_parts
        return LatencyPoint(
            objects=self.mapper.n_objects,
            frames=timed_frames,
            segments_per_frame=float(np.mean(nseg)),
            mapping_p50_ms=float(np.percentile(maps, 50)),
            mapping_p95_ms=float(np.percentile(maps, 95)),
            mapping_cpu_p50_ms=float(np.percentile(cpus, 50)),
            mapping_cpu_p95_ms=float(np.percentile(cpus, 95)),
            commit_p50_ms=float(np.percentile(commits, 50)) if stored else None,
            commit_p95_ms=float(np.percentile(commits, 95)) if stored else None,
            total_p50_ms=float(np.percentile(total, 50)),
            total_p95_ms=float(np.percentile(total, 95)),
            rss_mb=rss,
            stage_p50_ms={k: float(np.percentile(v, 50)) for k, v in stages.items()},
            commit_stage_p50_ms={k: float(np.percentile(v, 50)) for k, v in parts.items()},
            commit_stage_p95_ms={k: float(np.percentile(v, 95)) for k, v in parts.items()},
        )


def _empty_frame_at_next_full_merge(last: LocalGraph, every: int) -> LocalGraph:
    """A frame without segments at the first index after ``last`` where the full-map merge runs."""
    return LocalGraph(
        frame_idx=(last.frame_idx // every + 1) * every,
        timestamp=last.timestamp,
        T_world_cam=last.T_world_cam,
        K=last.K,
        width=last.width,
        height=last.height,
        segments=(),
        touching=np.zeros((0, 2), np.int64),
    )


def _full_merge_ms(spec: MapSpec, cfg: MappingConfig, mapper: Mapper, last: LocalGraph) -> float:
    """Time of one whole-map merge pass on a rehydrated copy of ``mapper``'s map (the copy is dropped)."""
    copy = Mapper(spec, cfg.model_copy(update={"refinement": "full"}), mapper.state())
    empty = _empty_frame_at_next_full_merge(last, cfg.stage2.full_every)
    t = time.perf_counter()
    copy.integrate(empty)
    return (time.perf_counter() - t) * 1e3


# ---------------------------------------------------------------------------------------------- quality


def merge_roots(deltas: Iterable[FrameDelta]) -> Callable[[str], str]:
    """The object each object id ended up in, following the deltas' merges (itself when never absorbed)."""
    into = {m.absorbed: m.into for d in deltas for m in d.merges}

    def root(o: str) -> str:
        while o in into:
            o = into[o]
        return o

    return root


def history_voxels(deltas: Sequence[FrameDelta], alive: Sequence[str]) -> dict[str, np.ndarray]:
    """Each alive object's cells aggregated from all its segments and those of objects merged into it.

    This is the map's geometry as the store serves it (``cypher/README.md``: aggregated from segments), not
    the capped working voxel set.
    """
    root = merge_roots(deltas)
    cells: dict[str, list[np.ndarray]] = {o: [] for o in alive}
    for d in deltas:
        for s in d.segments:
            r = root(s.object_id)
            if r in cells:
                cells[r].append(np.asarray(s.voxels, np.int64).reshape(-1, 3))
    return {
        o: (np.unique(np.concatenate(c), axis=0) if c else np.zeros((0, 3), np.int64))
        for o, c in cells.items()
    }


@dataclass(frozen=True)
class _Obj:
    id: str
    voxels: np.ndarray
    semantic: np.ndarray


def quality(
    graphs: Sequence[LocalGraph],
    spec: MapSpec,
    gt_dir: Path,
    modes: Sequence[str] = ("none", "active", "full"),
    base: MappingConfig | None = None,
) -> list[dict[str, Any]]:
    """Instance F1 (and the rest of ``service.eval``) of the map built in each refinement mode."""
    from service.eval.report import evaluate_map
    from service.sources.sim import load_ground_truth

    gt = load_ground_truth(gt_dir)
    base = base or MappingConfig()
    rows = []
    for mode in modes:
        cfg = base.model_copy(update={"refinement": mode})
        mapper = Mapper(spec, cfg)
        deltas, ms = [], []
        seq = list(graphs)
        if mode == "full" and seq:
            # ConceptGraphs merges once more when the sequence ends: an empty frame at the next period does it.
            seq.append(_empty_frame_at_next_full_merge(seq[-1], cfg.stage2.full_every))
        for g in seq:
            t = time.perf_counter()
            deltas.append(mapper.integrate(g))
            ms.append((time.perf_counter() - t) * 1e3)
        state = mapper.state()
        vox = history_voxels(deltas, [o.id for o in state.objects])
        objs = [_Obj(o.id, vox[o.id], o.semantic) for o in state.objects]
        # Background (floor, walls) is recognised by evaluate_map itself, as `ssg eval` does.
        rep = evaluate_map(objs, state.predicates, gt, spec.voxel_size)
        inst = rep.instances.as_dict()
        rows.append(
            {
                "mode": mode,
                "objects": len(objs) - rep.ignored_objects,
                "f1@0.5": inst["f1@0.5"],
                "f1@0.25": inst["f1@0.25"],
                "voxel_f1@0.5": rep.voxel_instances.f1[list(rep.voxel_instances.thresholds).index(0.5)],
                "precision@0.5": inst["precision@0.5"],
                "recall@0.5": inst["recall@0.5"],
                "over_segmented": inst["over_segmented"],
                "under_segmented": inst["under_segmented"],
                "background_objects": rep.ignored_objects,
                "merges": sum(len(d.merges) for d in deltas),
                "pruned": sum(o.retired_reason == "pruned" for d in deltas for o in d.objects),
                "mapping_ms_total": float(np.sum(ms)),
                "refinement_ms_total": float(
                    sum(v for d in deltas for k, v in d.timings_ms if k == "stage2")
                ),
                "mapping_ms_p95": float(np.percentile(ms, 95)) if ms else 0.0,
                "predicates": rep.predicates.as_dict(),
            }
        )
    return rows


def perceive(
    source: str, preset: str, frames: int | None = None, sets: list[str] | None = None
) -> tuple[list[LocalGraph], MapSpec, float]:
    """Run a preset's pipeline over a source once; returns the local graphs, a spec and frames/s. ``sets``:
    ``dotted.key=value`` overrides of the preset's pipeline config (``segmenter.max_proposals=64``)."""
    from service.sources import open_source
    from service.worker import FramePipeline, build_pipeline

    pipe: FramePipeline
    if sets:
        from service.bench.pipeline import override
        from service.pipeline.config import preset as pipeline_preset
        from service.pipeline.pipeline import Pipeline

        pipe = Pipeline.from_config(override(pipeline_preset(preset), sets))
    else:
        pipe = build_pipeline(preset)
    graphs = []
    t = time.perf_counter()
    for k, f in enumerate(open_source(source)):
        if frames is not None and k >= frames:
            break
        graphs.append(pipe.process(f))
    fps = len(graphs) / (time.perf_counter() - t) if graphs else 0.0
    spec = MapSpec(
        "bench-quality",
        pipe.encoder_name,
        pipe.semantic_dim,
        pipe.dense_dim,
        pipe.voxel_size,
    )
    return graphs, spec, fps
