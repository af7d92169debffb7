"""``ssg bench store``: per-frame commit latency of the graph store as a map grows, batched vs naive writes.

Each frame's delta has 30 segments (``new_per_frame`` new objects, the rest revisits of existing ones) with
512-d embeddings and about 2,000 voxels per object, as the mapper produces them. The batched path is
``MapStore.commit_frame`` (one managed transaction, ``UNWIND`` batches); the naive path writes the same
deltas with one auto-commit query per node (frame, each object, each segment) and per merge or predicate,
the way a first implementation would.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass
from importlib.resources import files
from typing import Any
from urllib.parse import urlparse

from service.bench.report import percentile_ms, print_table, write_json
from service.bench.synthetic_map import SyntheticMap
from service.errors import Conflict
from service.ids import frame_uid
from service.records import FrameDelta, MapSpec
from service.store import codec
from service.store.indexer import EmbeddingIndexer
from service.store.writer import MapStore


@dataclass(frozen=True)
class StoreBenchConfig:
    """What the store benchmark writes."""

    objects: int = 10_000
    """Grow the map until it holds this many objects."""
    checkpoints: tuple[int, ...] = (1_000, 5_000, 10_000)
    """Map sizes at which latency is reported (the frames just before each size is reached)."""
    window: int = 40
    """Frames per reported window."""
    segments_per_frame: int = 30
    new_per_frame: int = 20
    """New objects per frame; the other segments revisit existing objects (their state is rewritten)."""
    revisit_window: int | None = None
    """Revisit only among the most recent objects of this many (None: any object of the map, uniformly)."""
    voxels_per_object: int = 2_000
    embedding_dim: int = 512
    dense_dim: int = 512
    naive_frames: int = 30
    """Frames written the naive way, interleaved with the same deltas written by ``commit_frame``."""
    warmup_frames: int = 10
    """Frames committed to a scratch map (then deleted) before timing starts."""
    seed: int = 0


@functools.cache
def _naive(name: str) -> str:
    """A statement of the naive baseline (``service/bench/naive/<name>.cypher``: benchmark, not product)."""
    return files("service.bench").joinpath(f"naive/{name}.cypher").read_text(encoding="utf-8")


def _naive_commit(session: Any, map_id: str, delta: FrameDelta, prev_idx: int | None) -> None:
    """The same graph as ``commit_frame`` writes, one auto-commit query per node and per relationship."""
    frame_idx = delta.frame.frame_idx
    session.run(
        _naive("frame"),
        map_id=map_id,
        uid=frame_uid(map_id, frame_idx),
        idx=frame_idx,
        t=float(delta.frame.timestamp),
        prev_uid=None if prev_idx is None else frame_uid(map_id, prev_idx),
    ).consume()
    for o in delta.objects:
        c = o.centroid
        session.run(
            _naive("object"),
            id=o.id,
            map_id=map_id,
            first_frame=o.first_frame,
            last_frame=o.last_frame,
            n_obs=o.n_obs,
            weight=o.weight,
            cx=float(c[0]),
            cy=float(c[1]),
            cz=float(c[2]),
            bbox_min=codec.floats(o.bbox_min),
            bbox_max=codec.floats(o.bbox_max),
            embedding=codec.floats(o.semantic),
            dense=codec.f32_to_bytes(o.dense),
            voxels=codec.voxels_to_bytes(o.voxels),
        ).consume()
    for s in delta.segments:
        c = s.centroid
        session.run(
            _naive("segment"),
            id=s.id,
            map_id=map_id,
            frame_uid=frame_uid(map_id, frame_idx),
            frame_idx=frame_idx,
            object_id=s.object_id,
            cx=float(c[0]),
            cy=float(c[1]),
            cz=float(c[2]),
            n_points=s.n_points,
            view_score=s.view_score,
            dense=codec.f16_to_bytes(s.dense),
            semantic=codec.f16_to_bytes(s.semantic),
            voxels=codec.voxels_to_bytes(s.voxels),
        ).consume()
    for m in delta.merges:
        session.run(_naive("merge"), absorbed=m.absorbed, into=m.into, frame_idx=frame_idx).consume()
    for p in delta.predicates:
        session.run(
            _naive("predicate"),
            subject=p.subject,
            predicate=p.predicate,
            object=p.object,
            score=p.score,
            frame_idx=frame_idx,
        ).consume()
    session.run(_naive("map"), map_id=map_id, frame_idx=frame_idx).consume()


def _server_process(uri: str | None) -> Any:
    """The Neo4j process behind a loopback URI (to read its CPU time), or None when it is elsewhere."""
    if uri is None:
        return None
    import psutil

    parsed = urlparse(uri)
    if parsed.hostname not in ("127.0.0.1", "localhost") or parsed.port is None:
        return None
    try:
        for c in psutil.net_connections(kind="tcp"):
            if c.status == psutil.CONN_LISTEN and c.laddr.port == parsed.port and c.pid:
                return psutil.Process(c.pid)
    except (psutil.Error, OSError):
        return None
    return None


def _cpu_s(proc: Any) -> float:
    t = proc.cpu_times()
    return float(t.user + t.system)


def run_store_bench(
    driver: Any,
    cfg: StoreBenchConfig,
    *,
    database: str = "neo4j",
    progress: bool = True,
    uri: str | None = None,
) -> dict[str, Any]:
    """Run the benchmark on ``driver``'s database and return its figures (the maps it writes are deleted).

    With ``uri`` on this machine, the Neo4j process's CPU time per frame is reported too: on a shared machine
    it says what the work costs independently of the other load.

    Raises:
        Conflict: the database's vector index has another dimension than ``cfg.embedding_dim``.
    """
    store = MapStore(driver, database=database)
    try:
        store.apply_schema(cfg.embedding_dim)
    except Conflict as exc:
        raise Conflict(
            f"{exc}. Run the benchmark with --dim equal to the index's dimension, or on another database"
        ) from exc
    tag = f"{os.getpid()}-{int(time.time())}"
    warm_id, batched_id, naive_id, pair_id = (
        f"bench-store-warm-{tag}",
        f"bench-store-{tag}",
        f"bench-store-naive-{tag}",
        f"bench-store-pair-{tag}",
    )
    try:
        # Warm-up on a scratch map: query planning and JIT compilation are paid once per server, not per frame.
        wgen = _generator(store, cfg, warm_id)
        for i in range(cfg.warmup_frames):
            store.commit_frame(warm_id, wgen.next_delta(merge=i % 10 == 9))
        store.delete_map(warm_id)
        server = _server_process(uri)
        growth = _grow(store, _generator(store, cfg, batched_id), cfg, server, progress)
        windows, rows = _windows(cfg, growth, server)
        naive, naive_rows = _naive_vs_batched(driver, database, store, cfg, naive_id, pair_id)
        rows += naive_rows
        print_table(
            f"store commit latency per frame ({cfg.segments_per_frame} segments, {cfg.embedding_dim}-d embeddings, "
            f"~{cfg.voxels_per_object} voxels/object, {growth.payload_mb_per_frame:.2f} MB/frame); "
            f"naive/batched p50 ratio {naive['ratio_p50']:.1f}x; CPU per batched frame: client "
            f"{growth.client_cpu_ms:.1f} ms, server "
            + (f"{growth.server_cpu_ms:.1f} ms" if growth.server_cpu_ms is not None else "n/a"),
            ["path", "objects", "frames", "p50 ms", "p95 ms", "max ms", "client CPU ms", "server CPU ms"],
            rows,
        )
        return {
            "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
            "frames": len(growth.lat),
            "payload_mb_per_frame": growth.payload_mb_per_frame,
            "batched": windows,
            "batched_all": {"p50_ms": percentile_ms(growth.lat, 50), "p95_ms": percentile_ms(growth.lat, 95)},
            "naive": naive,
            "map_ids": [batched_id, naive_id, pair_id],
            "client_cpu_ms_per_frame": growth.client_cpu_ms,
            "server_cpu_ms_per_frame": growth.server_cpu_ms,
            "load_average": os.getloadavg(),
        }
    finally:
        for mid in (warm_id, batched_id, naive_id, pair_id):
            store.delete_map(mid)


def _generator(store: MapStore, cfg: StoreBenchConfig, map_id: str) -> SyntheticMap:
    """A new bench map in the store and the generator of its deltas."""
    spec = MapSpec(map_id, "bench", cfg.embedding_dim, cfg.dense_dim, 0.02, name="ssg bench store")
    store.ensure_map(spec)
    return SyntheticMap(
        spec,
        seed=cfg.seed,
        segments_per_frame=cfg.segments_per_frame,
        new_per_frame=cfg.new_per_frame,
        voxels_per_object=cfg.voxels_per_object,
        revisit_window=cfg.revisit_window,
    )


@dataclass
class _Growth:
    """What growing the batched map measured, frame by frame."""

    sizes: list[int]
    lat: list[float]
    cpu_marks: list[tuple[float, float]]
    """Cumulative CPU seconds after each frame (client, server), for CPU per frame in each window."""
    payload_mb_per_frame: float
    server_cpu0: float
    client_cpu_ms: float
    server_cpu_ms: float | None


def _grow(store: MapStore, gen: SyntheticMap, cfg: StoreBenchConfig, server: Any, progress: bool) -> _Growth:
    """Commit frames until the map holds ``cfg.objects`` objects, timing each commit."""
    map_id = gen.spec.map_id
    sizes: list[int] = []
    lat: list[float] = []
    cpu_marks: list[tuple[float, float]] = []
    payload_mb: list[float] = []
    client_cpu, server_cpu0 = 0.0, _cpu_s(server) if server else 0.0
    # The vector index's copies are written beside the commits, as the worker does (its server CPU counts).
    indexer = EmbeddingIndexer(store, map_id)
    frame = 0
    while gen.next_seq < cfg.objects:
        delta = gen.next_delta(merge=frame % 10 == 9)
        sizes.append(gen.next_seq)
        payload_mb.append(_payload_mb(delta))
        c0, t0 = time.process_time(), time.perf_counter()
        res = store.commit_frame(map_id, delta)
        lat.append(time.perf_counter() - t0)
        client_cpu += time.process_time() - c0
        cpu_marks.append((client_cpu, _cpu_s(server) if server else 0.0))
        assert res.applied
        indexer.queued(res.embeddings_queued)
        frame += 1
        if progress and frame % 50 == 0:
            print(f"  {gen.next_seq} objects, last commit {lat[-1] * 1000:.1f} ms", flush=True)
    indexer.close()
    return _Growth(
        sizes=sizes,
        lat=lat,
        cpu_marks=cpu_marks,
        payload_mb_per_frame=sum(payload_mb) / len(payload_mb),
        server_cpu0=server_cpu0,
        client_cpu_ms=1000 * client_cpu / len(lat),
        server_cpu_ms=1000 * (_cpu_s(server) - server_cpu0) / len(lat) if server else None,
    )


def _windows(cfg: StoreBenchConfig, g: _Growth, server: Any) -> tuple[list[dict[str, Any]], list[list[Any]]]:
    """Latency and CPU over the ``cfg.window`` frames before each checkpoint map size, and their table rows."""
    rows: list[list[Any]] = []
    windows: list[dict[str, Any]] = []
    for size in (*cfg.checkpoints, cfg.objects):
        if size > cfg.objects or any(w["objects"] == size for w in windows):
            continue
        end = next((i for i, s in enumerate(g.sizes) if s >= size), len(g.sizes) - 1) + 1
        start = max(0, end - cfg.window)
        sample = g.lat[start:end]
        c_start = g.cpu_marks[start - 1] if start > 0 else (0.0, g.server_cpu0)
        c_end = g.cpu_marks[end - 1]
        w = {
            "objects": size,
            "frames": len(sample),
            "p50_ms": percentile_ms(sample, 50),
            "p95_ms": percentile_ms(sample, 95),
            "max_ms": percentile_ms(sample, 100),
            "client_cpu_ms": 1000 * (c_end[0] - c_start[0]) / len(sample),
            "server_cpu_ms": 1000 * (c_end[1] - c_start[1]) / len(sample) if server else None,
        }
        windows.append(w)
        rows.append(["batched", size, len(sample), w["p50_ms"], w["p95_ms"], w["max_ms"],
                     f"{w['client_cpu_ms']:.1f}", "n/a" if server is None else f"{w['server_cpu_ms']:.1f}"])  # fmt: skip
    return windows, rows


def _naive_vs_batched(
    driver: Any, database: str, store: MapStore, cfg: StoreBenchConfig, naive_id: str, pair_id: str
) -> tuple[dict[str, Any], list[list[Any]]]:
    """Naive vs batched on the same deltas, interleaved frame by frame on two fresh maps, so that both see
    the same map sizes, the same warmed-up server and the same load from other processes."""
    ngen, pgen = _generator(store, cfg, naive_id), _generator(store, cfg, pair_id)
    naive_lat: list[float] = []
    pair_lat: list[float] = []
    prev: int | None = None
    with driver.session(database=database) as session:
        for i in range(cfg.naive_frames):
            pdelta = pgen.next_delta(merge=i % 10 == 9)
            t0 = time.perf_counter()
            store.commit_frame(pair_id, pdelta)
            pair_lat.append(time.perf_counter() - t0)
            delta = ngen.next_delta(merge=i % 10 == 9)
            t0 = time.perf_counter()
            _naive_commit(session, naive_id, delta, prev)
            naive_lat.append(time.perf_counter() - t0)
            prev = delta.frame.frame_idx
    naive: dict[str, Any] = {
        "frames": len(naive_lat),
        "objects": ngen.next_seq,
        "p50_ms": percentile_ms(naive_lat, 50),
        "p95_ms": percentile_ms(naive_lat, 95),
        "batched_p50_ms_same_frames": percentile_ms(pair_lat, 50),
        "batched_p95_ms_same_frames": percentile_ms(pair_lat, 95),
    }
    naive["ratio_p50"] = naive["p50_ms"] / naive["batched_p50_ms_same_frames"]
    rows = [
        ["batched, same deltas as naive", ngen.next_seq, len(pair_lat), naive["batched_p50_ms_same_frames"],
         naive["batched_p95_ms_same_frames"], percentile_ms(pair_lat, 100), "", ""],
        ["naive (auto-commit per node)", ngen.next_seq, len(naive_lat), naive["p50_ms"],
         naive["p95_ms"], percentile_ms(naive_lat, 100), "", ""],
    ]  # fmt: skip
    return naive, rows


def _payload_mb(delta: FrameDelta) -> float:
    """The large arrays' bytes as the store sends and keeps them (voxels compressed, embeddings as float64)."""
    n = 0
    for o in delta.objects:
        n += len(codec.voxels_to_bytes(o.voxels)) + o.dense.size * 4 + o.semantic.size * 8
    for s in delta.segments:
        n += len(codec.voxels_to_bytes(s.voxels)) + (s.dense.size + s.semantic.size) * 2
    return n / 1e6


def main(
    objects: int, json_path: Any, dim: int, new_per_frame: int = 20, revisit_window: int | None = None
) -> None:
    """Entry of the CLI command: the process's driver from the settings, the benchmark, the JSON."""
    from service.runtime import Runtime
    from service.store.driver import resolve_uri

    cfg = StoreBenchConfig(
        objects=objects,
        checkpoints=(*(c for c in (1_000, 5_000, 10_000) if c < objects), objects),
        embedding_dim=dim,
        new_per_frame=new_per_frame,
        revisit_window=revisit_window,
    )
    uri = resolve_uri()
    with Runtime.open() as runtime:
        figures = run_store_bench(runtime.driver, cfg, database=runtime.database, uri=uri)
    write_json(json_path, "store", figures)
