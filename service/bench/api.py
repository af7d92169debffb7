"""``ssg bench api``: text-query and Cypher latency through the HTTP API, and a bounded loopback load run.

Set-up: two maps of 1,000 and 10,000 objects (random unit embeddings plus a few "planted" objects whose
embedding is the text embedding of a known phrase) committed through ``MapStore.commit_frame``, kept between
runs (deterministic ids, reused when complete). The API runs with uvicorn in a child process on 127.0.0.1; the
clients run in this process. Every text query is checked: its planted object must rank first. Then the export of
the smallest map (all objects with voxels and embeddings) and a load run.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.bench.report import percentile_ms, print_table, write_json
from service.config import Settings
from service.ids import object_id
from service.records import FrameDelta, FrameInfo, MapSpec, ObjectState

PHRASES = (
    "a red coffee mug",
    "a wooden dining table",
    "an office chair",
    "a potted plant",
    "a laptop computer",
    "a teddy bear",
    "a yellow rubber duck",
    "a bookshelf full of books",
    "a floor lamp",
    "a television screen",
    "a bowl of fruit",
    "a pair of scissors",
    "a backpack",
    "a bicycle",
    "a refrigerator",
    "a toilet",
)
"""Texts whose embeddings are planted as objects; queries are these texts with another wording."""
QUERIES = (
    "coffee mug",
    "dining table",
    "chair for the office",
    "plant in a pot",
    "laptop",
    "teddy bear toy",
    "rubber duck",
    "bookshelf",
    "lamp standing on the floor",
    "television",
    "fruit bowl",
    "scissors",
    "backpack bag",
    "bicycle bike",
    "fridge refrigerator",
    "toilet",
)
OBJECTS_PER_FRAME = 250
DIM = 384
DEFAULT_SIZES = (1000, 10000)
EXPORTS = 10
"""Timed exports of the smallest map (each reads all its objects with their voxels and embeddings)."""


@dataclass(frozen=True)
class BenchMap:
    map_id: str
    n_objects: int
    planted: dict[str, str]
    """query text -> id of the object that must rank first."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _unit_rows(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def ensure_bench_map(runtime: Any, encoder: Any, n_objects: int, seed: int = 0) -> BenchMap:
    """Create (or reuse) the map ``bench-api-<n>`` with ``n_objects`` alive objects (``runtime``: a Runtime)."""
    from service.store.indexer import index_queued

    store = runtime.store()
    store.apply_schema(DIM)
    map_id = f"bench-api-{n_objects}"
    planted_ids = {q: object_id(map_id, i) for i, q in enumerate(QUERIES)}
    with runtime.reader() as reader:
        summary = next((m for m in reader.list_maps() if m.map_id == map_id), None)
    if summary is not None and summary.n_objects == n_objects:
        return BenchMap(map_id, n_objects, planted_ids)
    if summary is not None:
        raise RuntimeError(f"map {map_id} exists with {summary.n_objects} objects; expected {n_objects}")
    store.ensure_map(
        MapSpec(
            map_id=map_id, encoder=encoder.name, semantic_dim=DIM, dense_dim=8, voxel_size=0.05, name="bench"
        )
    )
    rng = np.random.default_rng(seed)
    emb = _unit_rows(rng.standard_normal((n_objects, DIM)))
    emb[: len(PHRASES)] = encoder.encode_text(list(PHRASES))
    centroids = rng.uniform(-20, 20, (n_objects, 3)).astype(np.float32)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    for f, start in enumerate(range(0, n_objects, OBJECTS_PER_FRAME)):
        objs = []
        for i in range(start, min(n_objects, start + OBJECTS_PER_FRAME)):
            c = centroids[i]
            cell = np.floor(c / 0.05).astype(np.int32)
            objs.append(
                ObjectState(
                    id=object_id(map_id, i),
                    first_frame=f,
                    last_frame=f,
                    n_obs=1,
                    weight=1.0,
                    centroid=c,
                    bbox_min=c - 0.1,
                    bbox_max=c + 0.1,
                    descriptor=np.zeros(11, np.float32),
                    dense=np.full(8, 8**-0.5, np.float32),
                    semantic=emb[i],
                    voxels=(cell + np.arange(8)[:, None] * np.array([1, 0, 0])).astype(np.int32),
                )
            )
        info = FrameInfo(frame_idx=f, timestamp=float(f), T_world_cam=np.eye(4), K=K, width=640, height=480)
        store.commit_frame(
            map_id,
            FrameDelta(frame=info, segments=(), created=tuple(o.id for o in objs), objects=tuple(objs)),
        )
    index_queued(store, map_id)  # the worker's indexer would have written them
    return BenchMap(map_id, n_objects, planted_ids)


def _serve(settings: Settings, port: int) -> None:
    import uvicorn

    # The server as `ssg api` runs it (its text encoders on api.encoder_threads intra-op threads).
    from service.api.app import create_app

    uvicorn.run(create_app(settings), host="127.0.0.1", port=port, log_level="warning", access_log=False)


def wait_ready(base: str, timeout_s: float = 120.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(base + "/ready", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the API at {base} did not become ready in {timeout_s:g} s")


def _latencies(client: Any, n: int, make: Any) -> tuple[list[float], int]:
    samples, errors = [], 0
    for i in range(n):
        t0 = time.perf_counter()
        ok = make(client, i)
        samples.append(time.perf_counter() - t0)
        errors += 0 if ok else 1
    return samples, errors


async def _load(base: str, maps: list[BenchMap], clients: int, duration_s: float) -> dict[str, Any]:
    import httpx

    stop_at = time.monotonic() + duration_s
    counts = {"ok": 0, "errors": 0}
    error_kinds: dict[str, int] = {}
    lat: list[float] = []
    kinds = ("text", "cypher", "object", "list")
    by_kind: dict[str, list[float]] = {k: [] for k in kinds}

    async def worker(k: int, client: httpx.AsyncClient) -> None:
        i = k
        while time.monotonic() < stop_at:
            m = maps[i % len(maps)]
            kind = kinds[i % len(kinds)]
            t0 = time.perf_counter()
            try:
                if kind == "text":
                    r = await client.post(
                        f"/maps/{m.map_id}/query/text", json={"text": QUERIES[i % len(QUERIES)], "top_k": 5}
                    )
                elif kind == "cypher":
                    r = await client.post(
                        "/cypher",
                        json={
                            "query": "MATCH (o:Object {id: $id}) RETURN o.id, o.n_obs",
                            "params": {"id": object_id(m.map_id, i % m.n_objects)},
                        },
                    )
                elif kind == "object":
                    r = await client.get(f"/objects/{object_id(m.map_id, (i * 7) % m.n_objects)}")
                else:
                    r = await client.get(
                        f"/maps/{m.map_id}/objects", params={"near": "0,0,0", "radius": 3.0, "limit": 20}
                    )
                good = r.status_code == 200
                if not good:
                    key = f"{kind} {r.status_code}: {r.text[:120]}"
                    error_kinds[key] = error_kinds.get(key, 0) + 1
            except httpx.HTTPError as exc:
                good = False
                key = f"{kind} {type(exc).__name__}"
                error_kinds[key] = error_kinds.get(key, 0) + 1
            lat.append(time.perf_counter() - t0)
            by_kind[kind].append(lat[-1])
            counts["ok" if good else "errors"] += 1
            i += clients

    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, timeout=30.0, limits=limits) as client:
        t0 = time.monotonic()
        await asyncio.gather(*(worker(k, client) for k in range(clients)))
        elapsed = time.monotonic() - t0
    total = counts["ok"] + counts["errors"]
    return {
        "clients": clients,
        "duration_s": elapsed,
        "requests": total,
        "errors": counts["errors"],
        "error_kinds": error_kinds,
        "throughput_rps": total / elapsed if elapsed > 0 else 0.0,
        "p50_ms": percentile_ms(lat, 50),
        "p95_ms": percentile_ms(lat, 95),
        "by_kind": {
            k: {"requests": len(v), "p50_ms": percentile_ms(v, 50), "p95_ms": percentile_ms(v, 95)}
            for k, v in by_kind.items()
        },
    }


def run(
    settings: Settings,
    *,
    sizes: tuple[int, ...] = DEFAULT_SIZES,
    queries: int = 200,
    clients: int = 32,
    duration_s: float = 60.0,
    json_path: Path | None = None,
    keep: bool = False,
) -> dict[str, Any]:
    """Run the benchmark and print its table; returns the figures (also written to ``json_path``).

    The bench maps are deleted at the end unless ``keep`` (then the next run reuses them).
    """
    from service.pipeline.encoders import CONSE_NAME, text_encoder_for
    from service.runtime import Runtime

    if not 1 <= clients <= 256 or not 0 < duration_s <= 600:
        from service.errors import InvalidInput

        raise InvalidInput("clients must be in 1..256 and duration in (0, 600] s")
    import torch

    torch.set_num_threads(1)  # as in the server process: the figure is one request's encoding cost
    encoder = text_encoder_for(CONSE_NAME)
    with Runtime.open(settings) as runtime:
        t0 = time.perf_counter()
        maps = [ensure_bench_map(runtime, encoder, n) for n in sizes]
        setup_s = time.perf_counter() - t0
    enc_samples = []
    for i in range(50):
        t = time.perf_counter()
        encoder.encode_text([QUERIES[i % len(QUERIES)]])
        enc_samples.append(time.perf_counter() - t)
    figures: dict[str, Any] = {
        "setup_s": setup_s,
        "encode_text_ms": {"p50": percentile_ms(enc_samples, 50), "p95": percentile_ms(enc_samples, 95)},
    }
    port = _free_port()
    server = _start_server(settings, port)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base)
        rows = _measure(base, maps, queries, figures)
        load = asyncio.run(_load(base, maps, clients, duration_s))
        figures["load"] = load
    finally:
        _stop(server)
        if not keep:
            with Runtime.open(settings) as cleanup:
                for m in maps:
                    cleanup.store().delete_map(m.map_id)
    _print(rows, figures)
    write_json(json_path, "api", figures)
    return figures


def _start_server(settings: Settings, port: int) -> Any:
    """The API in a child process (uvicorn, one worker) on 127.0.0.1:``port`` with open reads."""
    api_settings = settings.model_copy(
        update={
            "api": settings.api.model_copy(update={"host": "127.0.0.1", "port": port, "open_reads": True})
        }
    )
    server = mp.get_context("spawn").Process(target=_serve, args=(api_settings, port), daemon=True)
    server.start()
    return server


def _stop(server: Any) -> None:
    server.terminate()
    server.join(timeout=10)
    if server.is_alive():
        server.kill()


def _measure(base: str, maps: list[BenchMap], queries: int, figures: dict[str, Any]) -> list[list[Any]]:
    """Sequential latencies: text queries on each map, then a Cypher lookup by id; returns the table's rows."""
    import httpx

    rows = []
    with httpx.Client(base_url=base, timeout=30.0) as client:
        for m in maps:
            rows.extend(_text_latency(client, m, queries, figures))
        rows.append(_lookup_latency(client, maps[-1], queries, figures))
        rows.append(_export_latency(client, maps[0], EXPORTS, figures))
    return rows


def _text_latency(client: Any, m: BenchMap, queries: int, figures: dict[str, Any]) -> list[list[Any]]:
    """Text queries on one map: repeated texts (the 16 queries, cached after the warm-up) and new ones (each
    text seen once, so each is encoded); the planted object must rank first in both."""
    wrong: list[str] = []

    def ask(c: Any, q: str, planted: str) -> bool:
        r = c.post(f"/maps/{m.map_id}/query/text", json={"text": q, "top_k": 5})
        if r.status_code != 200:
            return False
        if r.json()["hits"][0]["object"]["id"] != planted:
            wrong.append(q)
        return True

    def repeated(c: Any, i: int) -> bool:
        q = QUERIES[i % len(QUERIES)]
        return ask(c, q, m.planted[q])

    def new(c: Any, i: int) -> bool:
        q = QUERIES[i % len(QUERIES)]
        return ask(c, f"{q}, please ({m.n_objects}-{i})", m.planted[q])

    _latencies(client, 20, repeated)  # warm-up: encoder load, query plans, the 16 texts cached
    wrong.clear()
    out = []
    for kind, make in (("repeated", repeated), ("new", new)):
        samples, errors = _latencies(client, queries, make)
        wrong_top1 = len(wrong)
        wrong.clear()
        methods = {
            client.post(f"/maps/{m.map_id}/query/text", json={"text": "lamp", "top_k": 5}).json()["method"]
        }
        key = f"text_query_{m.n_objects}" if kind == "repeated" else f"text_query_new_{m.n_objects}"
        figures[key] = {
            "texts": kind,
            "p50_ms": percentile_ms(samples, 50),
            "p95_ms": percentile_ms(samples, 95),
            "errors": errors,
            "wrong_top1": wrong_top1,
            "method": sorted(methods),
        }
        out.append(
            [
                f"text query, {m.n_objects} objects, {kind} texts",
                percentile_ms(samples, 50),
                percentile_ms(samples, 95),
                "<= 20" if kind == "repeated" else "(stated)",
                errors + wrong_top1,
            ]
        )
    return out


def _lookup_latency(client: Any, m: BenchMap, queries: int, figures: dict[str, Any]) -> list[Any]:
    def lookup(c: Any, i: int) -> bool:
        oid = object_id(m.map_id, (i * 37) % m.n_objects)
        r = c.post(
            "/cypher",
            json={
                "query": "MATCH (o:Object {id: $id}) RETURN o.id AS id, o.n_obs AS n_obs",
                "params": {"id": oid},
            },
        )
        return r.status_code == 200 and r.json()["rows"][0][0] == oid

    _latencies(client, 20, lookup)
    samples, errors = _latencies(client, queries, lookup)
    figures["cypher_lookup_by_id"] = {
        "p50_ms": percentile_ms(samples, 50),
        "p95_ms": percentile_ms(samples, 95),
        "errors": errors,
    }
    return [
        f"Cypher lookup by id, {m.n_objects} objects",
        percentile_ms(samples, 50),
        percentile_ms(samples, 95),
        "<= 10",
        errors,
    ]


def _export_latency(client: Any, m: BenchMap, n: int, figures: dict[str, Any]) -> list[Any]:
    """``GET /maps/{id}/export.json`` of the smallest map: every object with its voxels and embedding."""

    def export(c: Any, i: int) -> bool:
        r = c.get(f"/maps/{m.map_id}/export.json")
        return r.status_code == 200 and len(r.json()["objects"]) == m.n_objects

    _latencies(client, 2, export)
    samples, errors = _latencies(client, n, export)
    figures[f"export_{m.n_objects}"] = {
        "p50_ms": percentile_ms(samples, 50),
        "p95_ms": percentile_ms(samples, 95),
        "errors": errors,
    }
    return [
        f"export.json, {m.n_objects} objects",
        percentile_ms(samples, 50),
        percentile_ms(samples, 95),
        "-",
        errors,
    ]


def _print(rows: list[list[Any]], figures: dict[str, Any]) -> None:
    load = figures["load"]
    print_table(
        "ssg bench api (HTTP on 127.0.0.1, uvicorn 1 worker; latencies in ms)",
        ["measure", "p50", "p95", "target p95", "errors"],
        rows,
    )
    print(
        f"\nload: {load['clients']} clients x {load['duration_s']:.0f} s: {load['requests']} requests, "
        f"{load['errors']} errors, {load['throughput_rps']:.0f} req/s (p50 {load['p50_ms']:.1f} ms, p95 {load['p95_ms']:.1f} ms)"
    )
    for kind, n in sorted(load["error_kinds"].items(), key=lambda kv: -kv[1])[:5]:
        print(f"  {n} x {kind}")
    for kind, lat in load["by_kind"].items():
        print(f"  {kind}: {lat['requests']} requests, p50 {lat['p50_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms")
    print(
        f"text encoding alone (MiniLM, CPU): p50 {figures['encode_text_ms']['p50']:.1f} ms, p95 {figures['encode_text_ms']['p95']:.1f} ms"
    )
