"""``ssg bench fleet``: many writer processes into one Neo4j while API clients query it.

Each writer is its own process (its own driver, lease and ``Worker``) mapping its own map from precomputed
local graphs (a ``SyntheticScene`` seen frame by frame: about 20 re-observed and 10 new objects a frame, no
perception), so the figure is the store's and the backend's. In one run:

1. idle: ``clients`` API clients run text, object and Cypher queries for ``idle_s`` with no writer;
2. one writer maps ``frames`` frames while the clients run;
3. ``writers`` writers map ``frames`` frames each, all at once, while the clients run.

With ``writer_nice`` each writer process lowers its CPU priority first (``service.priority``, what
``ssg map --nice`` does), in both writer phases; 0 (the default) leaves it as started.

Frames/s is all committed frames over the time from the common start to the last commit. After each phase the
graph is checked: every frame index present exactly once per map (lost, duplicated) and the segments stored
against those sent. Text queries go to a 10,000-object map (``ssg bench api``'s) so they measure the ranking at
that size under write load; object and Cypher queries read the maps being written. A 429 from the Cypher gate
is retried after its Retry-After, as a client should, and counted apart from errors.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from service.bench.report import percentile_ms, print_table, speed_probe_s, write_json
from service.config import Settings

SEMANTIC_DIM = 384
DENSE_DIM = 64
VOXEL = 0.05
SEGMENTS = 30
NEW_PER_FRAME = 10
KINDS = ("text", "object", "cypher")


class PrecomputedPipeline:
    """A ``FramePipeline`` that returns local graphs computed before the run, by frame index."""

    encoder_name = "synthetic"
    semantic_dim = SEMANTIC_DIM
    dense_dim = DENSE_DIM
    voxel_size = VOXEL

    def __init__(self, graphs: list[Any]) -> None:
        self.graphs = {g.frame_idx: g for g in graphs}

    def process(self, frame: Any) -> Any:
        return self.graphs[frame.frame_idx]


def local_graphs(seed: int, frames: int) -> list[Any]:
    """The local graphs a writer maps: about 20 objects seen again and 10 new ones per frame."""
    from service.mapping.synthetic import SyntheticScene

    scene = SyntheticScene(
        dense_dim=DENSE_DIM, semantic_dim=SEMANTIC_DIM, voxel_size=VOXEL, seed=seed, row=40
    )
    scene.add_objects(2 * SEGMENTS)
    rng = np.random.default_rng(seed)
    out = []
    for f in range(frames):
        seen = scene.neighbourhood(SEGMENTS - NEW_PER_FRAME, rng)
        out.append(scene.observe(f, seen + scene.add_objects(NEW_PER_FRAME), split_prob=0.15, rng=rng))
    return out


def _writer(
    settings: Settings, map_id: str, seed: int, frames: int, nice: int, go: Any, ready: Any, out: Any
) -> None:
    """One writer process: lower its priority by ``nice``, precompute, open the worker, wait for ``go``, map,
    report through ``out``."""
    from service.priority import lower_priority

    niceness = lower_priority(nice)  # first: the threads started below inherit it
    from service.mapping.config import MappingConfig
    from service.mapping.synthetic import synthetic_frames
    from service.runtime import Runtime
    from service.worker import Worker, WorkerOptions

    result: dict[str, Any] = {
        "map_id": map_id, "error": None, "commit_at": [], "segments_sent": 0, "niceness": niceness
    }  # fmt: skip
    try:
        graphs = local_graphs(seed, frames)
        result["segments_sent"] = sum(len(g.segments) for g in graphs)

        def source() -> Any:
            ready.release()  # the worker is open (lease, schema, state): wait for the common start
            go.wait()
            result["started_at"] = time.time()
            yield from synthetic_frames(frames)

        options = WorkerOptions(on_commit=lambda _i: result["commit_at"].append(time.time()))
        with Runtime.open(settings, start_local=False) as runtime:
            worker = Worker(runtime.store(), map_id, PrecomputedPipeline(graphs), MappingConfig(), options)
            report = worker.run(source())
        result.update(
            frames_committed=report.frames_committed,
            retries=report.retries,
            commits_already_applied=report.commits_already_applied,
            commit_ms=report.stage_ms.get("commit", []),
        )
    except BaseException as exc:  # reported to the parent, which counts it as an error
        ready.release()
        result["error"] = f"{type(exc).__name__}: {exc}"
    out.put(result)


class ApiLoad:
    """``clients`` concurrent HTTP clients cycling text, object and Cypher queries until stopped (a thread)."""

    def __init__(self, base: str, clients: int, text_map: Any, write_maps: list[str]) -> None:
        self.base, self.clients, self.text_map = base, clients, text_map
        self.write_maps = write_maps
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.samples: dict[str, list[float]] = {k: [] for k in KINDS}
        self.errors: dict[str, int] = {}
        self.retried_429 = 0

    def start(self) -> ApiLoad:
        self._stop.clear()
        self.samples = {k: [] for k in KINDS}
        self.errors, self.retried_429 = {}, 0
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()
        return self

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60)
        return {
            "requests": sum(len(v) for v in self.samples.values()),
            "errors": sum(self.errors.values()),
            "error_kinds": dict(self.errors),
            "retried_429": self.retried_429,
            **{f"{k}_p{q}_ms": percentile_ms(v, q) for k, v in self.samples.items() for q in (50, 95)},
        }

    async def _run(self) -> None:
        import httpx

        limits = httpx.Limits(max_connections=self.clients, max_keepalive_connections=self.clients)
        async with httpx.AsyncClient(base_url=self.base, timeout=30.0, limits=limits) as client:
            await asyncio.gather(*(self._client(k, client) for k in range(self.clients)))

    async def _client(self, k: int, client: Any) -> None:
        from service.bench.api import QUERIES

        i = k
        while not self._stop.is_set():
            kind = KINDS[i % len(KINDS)]
            t0 = time.perf_counter()
            try:
                while True:
                    r = await self._ask(client, kind, i, QUERIES)
                    if r.status_code != 429:
                        break
                    self.retried_429 += 1
                    await asyncio.sleep(float(r.headers.get("retry-after", "0.05")) / 20)
                ok = r.status_code == 200
                key = f"{kind} {r.status_code}: {r.text[:100]}"
            except Exception as exc:  # a failed request is an error of the run, not of the harness
                ok, key = False, f"{kind} {type(exc).__name__}"
            if ok:
                self.samples[kind].append(time.perf_counter() - t0)
            else:
                self.errors[key] = self.errors.get(key, 0) + 1
            i += self.clients

    async def _ask(self, client: Any, kind: str, i: int, queries: tuple[str, ...]) -> Any:
        if kind == "text":
            body = {"text": queries[i % len(queries)], "top_k": 5}
            return await client.post(f"/maps/{self.text_map.map_id}/query/text", json=body)
        target = self.write_maps[i % len(self.write_maps)] if self.write_maps else self.text_map.map_id
        if kind == "object":
            params = {"near": f"{(i % 20) * 1.0},{(i % 7) * 1.0},0", "radius": 2.0, "limit": 20}
            return await client.get(f"/maps/{target}/objects", params=params)
        query = "MATCH (o:Object {map_id: $m}) WHERE o.retired_frame IS NULL RETURN count(o) AS n"
        return await client.post("/cypher", json={"query": query, "params": {"m": target}})


def _writers_phase(
    settings: Settings, maps: list[str], frames: int, nice: int, load: ApiLoad
) -> tuple[list[dict[str, Any]], float, dict[str, Any]]:
    """Run one writer process per map, all started together while ``load`` runs; returns their results,
    the aggregate frames/s and the load's figures."""
    ctx = mp.get_context("spawn")
    go, ready, out = ctx.Event(), ctx.Semaphore(0), ctx.Queue()
    procs = [
        ctx.Process(target=_writer, args=(settings, m, 1000 + k, frames, nice, go, ready, out), daemon=True)
        for k, m in enumerate(maps)
    ]
    for p in procs:
        p.start()
    for _ in procs:
        ready.acquire(timeout=600)
    load.start()
    time.sleep(1.0)  # the clients are running before the writers start
    go.set()
    results = [out.get(timeout=1800) for _ in procs]
    api = load.stop()
    for p in procs:
        p.join(timeout=60)
    starts = [r["started_at"] for r in results if "started_at" in r]
    ends = [r["commit_at"][-1] for r in results if r["commit_at"]]
    committed = sum(len(r["commit_at"]) for r in results)
    fps = committed / (max(ends) - min(starts)) if starts and ends and max(ends) > min(starts) else 0.0
    return results, fps, api


def _warm_up(base: str, text_map: Any) -> None:
    """Load the API's text encoder and plans before anything is timed: each text once, a read of each kind."""
    import httpx

    from service.bench.api import QUERIES

    with httpx.Client(base_url=base, timeout=120.0) as client:
        for q in QUERIES:
            client.post(f"/maps/{text_map.map_id}/query/text", json={"text": q, "top_k": 5})
        client.get(f"/maps/{text_map.map_id}/objects", params={"near": "0,0,0", "radius": 2.0, "limit": 20})
        query = "MATCH (o:Object {map_id: $m}) WHERE o.retired_frame IS NULL RETURN count(o) AS n"
        client.post("/cypher", json={"query": query, "params": {"m": text_map.map_id}})


def _check(runtime: Any, results: list[dict[str, Any]], frames: int) -> dict[str, int]:
    """Frames lost and duplicated, segments missing and extra, against what each writer sent."""
    lost = dup = missing = extra = 0
    with runtime.read_session() as session:
        for r in results:
            rec = session.run(
                "MATCH (f:Frame {map_id: $m}) RETURN count(f) AS n, count(DISTINCT f.idx) AS d",
                m=r["map_id"],
            ).single()
            segs = session.run("MATCH (s:Segment {map_id: $m}) RETURN count(s) AS n", m=r["map_id"]).single()
            n, d = int(rec["n"]), int(rec["d"])
            lost += max(0, frames - d)
            dup += n - d
            stored = int(segs["n"])
            missing += max(0, r["segments_sent"] - stored)
            extra += max(0, stored - r["segments_sent"])
    return {
        "frames_lost": lost,
        "frames_duplicated": dup,
        "segments_missing": missing,
        "segments_extra": extra,
    }


def _check_args(writers: int, frames: int, clients: int, writer_nice: int) -> None:
    """Raises InvalidInput for a count out of range or a writer nice outside 0..19."""
    from service.errors import InvalidInput
    from service.priority import check_nice

    if not 1 <= writers <= 64 or not 2 <= frames <= 2000 or not 1 <= clients <= 256:
        raise InvalidInput("writers must be in 1..64, frames in 2..2000 and clients in 1..256")
    check_nice(writer_nice, "writer_nice")


def run(
    settings: Settings,
    *,
    writers: int = 8,
    frames: int = 40,
    clients: int = 16,
    idle_s: float = 15.0,
    writer_nice: int = 0,
    json_path: Path | None = None,
) -> dict[str, Any]:
    """Run the benchmark and print its table; returns the figures (also written to ``json_path``)."""
    from service.bench.api import _free_port, _start_server, _stop, ensure_bench_map, wait_ready
    from service.pipeline.encoders import CONSE_NAME, text_encoder_for
    from service.runtime import Runtime

    _check_args(writers, frames, clients, writer_nice)
    from service.store.driver import resolve_uri

    uri = resolve_uri(settings)  # the writers are told the URI, so they never start a Neo4j of their own
    settings = settings.model_copy(update={"neo4j": settings.neo4j.model_copy(update={"uri": uri})})
    probe_before = speed_probe_s()
    tag = uuid.uuid4().hex[:6]
    single_maps = [f"fleet-{tag}-single"]
    many_maps = [f"fleet-{tag}-w{k}" for k in range(writers)]
    with Runtime.open(settings) as runtime:
        runtime.store().apply_schema(SEMANTIC_DIM)
        text_map = ensure_bench_map(runtime, text_encoder_for(CONSE_NAME), 10_000)
        port = _free_port()
        server = _start_server(settings, port)
        base = f"http://127.0.0.1:{port}"
        try:
            wait_ready(base)
            _warm_up(base, text_map)
            idle_load = ApiLoad(base, clients, text_map, [text_map.map_id]).start()
            time.sleep(idle_s)
            idle = idle_load.stop()
            single, single_fps, single_api = _writers_phase(
                settings, single_maps, frames, writer_nice, ApiLoad(base, clients, text_map, single_maps)
            )
            many, many_fps, many_api = _writers_phase(
                settings, many_maps, frames, writer_nice, ApiLoad(base, clients, text_map, many_maps)
            )
            checks = {"single": _check(runtime, single, frames), "many": _check(runtime, many, frames)}
        finally:
            _stop(server)
            for m in single_maps + many_maps:
                runtime.store().delete_map(m)
    commit_ms = [ms for r in many for ms in r.get("commit_ms", [])]
    writer_errors = [r["error"] for r in single + many if r["error"]]
    figures: dict[str, Any] = {
        "writers": writers,
        "frames_per_writer": frames,
        "clients": clients,
        "writer_nice": writer_nice,
        "writer_niceness": sorted({r["niceness"] for r in single + many}),
        "frames_per_s": many_fps,
        "single_writer_frames_per_s": single_fps,
        "ratio": many_fps / single_fps if single_fps > 0 else float("nan"),
        "commit_p50_ms": float(np.percentile(commit_ms, 50)) if commit_ms else float("nan"),
        "commit_p95_ms": float(np.percentile(commit_ms, 95)) if commit_ms else float("nan"),
        "single_writer_commit_p95_ms": float(np.percentile(single[0].get("commit_ms") or [np.nan], 95)),
        "frames_lost": checks["single"]["frames_lost"] + checks["many"]["frames_lost"],
        "frames_duplicated": checks["single"]["frames_duplicated"] + checks["many"]["frames_duplicated"],
        "segments_missing": checks["single"]["segments_missing"] + checks["many"]["segments_missing"],
        "segments_extra": checks["single"]["segments_extra"] + checks["many"]["segments_extra"],
        "errors": len(writer_errors) + single_api["errors"] + many_api["errors"],
        "writer_errors": writer_errors,
        "retries": sum(r.get("retries", 0) for r in single + many),
        "api_text_p95_ms": many_api["text_p95_ms"],
        "api_text_p95_idle_ms": idle["text_p95_ms"],
        "api_text_p95_single_writer_ms": single_api["text_p95_ms"],
        "api": {"idle": idle, "single_writer": single_api, "writers": many_api},
        "speed_probe_before": probe_before,
        "speed_probe_after": speed_probe_s(),
    }
    _print(figures)
    write_json(json_path, "fleet", figures)
    return figures


def _print(f: dict[str, Any]) -> None:
    api = f["api"]
    rows = [
        ["idle (no writer)", "", "", api["idle"]["text_p95_ms"], api["idle"]["object_p95_ms"],
         api["idle"]["cypher_p95_ms"], api["idle"]["errors"]],
        ["1 writer", f["single_writer_frames_per_s"], f["single_writer_commit_p95_ms"],
         api["single_writer"]["text_p95_ms"], api["single_writer"]["object_p95_ms"],
         api["single_writer"]["cypher_p95_ms"], api["single_writer"]["errors"]],
        [f"{f['writers']} writers", f["frames_per_s"], f["commit_p95_ms"], api["writers"]["text_p95_ms"],
         api["writers"]["object_p95_ms"], api["writers"]["cypher_p95_ms"], api["writers"]["errors"]],
    ]  # fmt: skip
    print_table(
        f"ssg bench fleet ({f['frames_per_writer']} frames per writer, {f['clients']} API clients, writer nice "
        f"+{f['writer_nice']}; ms)",
        ["phase", "frames/s", "commit p95", "text p95", "object p95", "Cypher p95", "API errors"],
        rows,
    )
    print(
        f"\nratio {f['writers']} writers / 1: {f['ratio']:.2f} (target >= 1.5); frames lost {f['frames_lost']}, "
        f"duplicated {f['frames_duplicated']}; segments missing {f['segments_missing']}, extra "
        f"{f['segments_extra']}; errors {f['errors']}; store retries {f['retries']}; text p95 under load / "
        f"idle: {f['api_text_p95_ms'] / f['api_text_p95_idle_ms']:.2f} (target <= 2)"
    )
    for e in f["writer_errors"][:5]:
        print(f"  writer error: {e}")
