"""``ssg bench history``: what "as of frame n" reads cost against the plain listing, on a worker-made map.

The map is made by the worker from the synthetic stand-in of the pipeline (objects re-observed frame after
frame, merges), so every object has a version per frame that changed it. Timed through ``MapReader`` on one
READ session, sequentially: the listing now, the listing as of several frames (``object_states_as_of``: the
objects' versions), and the observed cells as of the middle frame (``objects_as_of``: every segment's voxels,
what the console's scene and ``export.ply?as_of=`` read).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from service.bench.report import percentile_ms, print_table, write_json

MAP_ID = "bench-history"


def _time(fn: Any, repeats: int) -> tuple[list[float], int]:
    fn()  # warm-up: query plans
    samples, n = [], 0
    for _ in range(repeats):
        t = time.perf_counter()
        n = len(fn())
        samples.append(time.perf_counter() - t)
    return samples, n


def main(frames: int, repeats: int, seed: int, json_path: Path | None) -> dict[str, Any]:
    """Map ``frames`` synthetic frames, time the reads, print the table, write the JSON, delete the map."""
    from service.mapping.config import MappingConfig
    from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
    from service.runtime import Runtime
    from service.store.models import ObjectQuery
    from service.worker import Worker, WorkerOptions

    with Runtime.open() as runtime:
        store = runtime.store()
        store.delete_map(MAP_ID, force=True)  # an interrupted run's map
        t0 = time.perf_counter()
        Worker(store, MAP_ID, SyntheticPipeline(seed=seed), MappingConfig(), WorkerOptions()).run(
            synthetic_frames(frames)
        )
        setup_s = time.perf_counter() - t0
        rows: list[list[Any]] = []
        figures: dict[str, Any] = {"frames": frames, "repeats": repeats, "setup_s": setup_s}
        try:
            with runtime.reader() as reader:
                cases: list[tuple[str, str, Any]] = [
                    ("objects now", "now", lambda: reader.objects(MAP_ID, ObjectQuery(limit=1000)))
                ]
                for k in sorted({0, frames // 4, frames // 2, frames - 1}):
                    cases.append(
                        (
                            f"objects as of frame {k}",
                            f"as_of_{k}",
                            lambda k=k: reader.objects(MAP_ID, ObjectQuery(as_of=k, limit=1000)),
                        )
                    )
                mid = frames // 2
                cases.append(
                    (
                        f"observed cells as of frame {mid}",
                        f"cells_as_of_{mid}",
                        lambda: reader.objects_as_of(MAP_ID, mid),
                    )
                )
                for label, key, fn in cases:
                    samples, n = _time(fn, repeats)
                    p50, p95 = percentile_ms(samples, 50), percentile_ms(samples, 95)
                    figures[key] = {"p50_ms": p50, "p95_ms": p95, "objects": n}
                    rows.append([label, n, p50, p95])
        finally:
            store.delete_map(MAP_ID, force=True)
    print_table(
        f"history reads, {frames}-frame synthetic map ({repeats} sequential reads each)",
        ["read", "objects", "p50 ms", "p95 ms"],
        rows,
    )
    write_json(json_path, "history", figures)
    return figures
