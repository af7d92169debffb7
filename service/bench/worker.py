"""``ssg bench worker``: the same frames through perception alone and through the whole pipelined worker.

The frames (a generated sequence, or ``--source``) are read into memory first, so neither run pays for
decoding files. Perception alone is the preset's ``Pipeline.process`` over the frames; the whole worker is
``Worker.run`` (perception on its thread one frame ahead, association and the commit to Neo4j on the calling
thread) into a fresh map; with ``serial`` the serial worker (``pipeline_depth`` 0) too. Sustained frames/s is
measured between the first and the last frame finished (perceived, or committed), so neither the pipeline's
fill nor the worker's open and close count. Perception alone runs before and after the workers and the ratio
is against the mean of its two runs: this machine's speed drifts within minutes.
"""

from __future__ import annotations

import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from service.bench.report import print_table, speed_probe_s, write_json
from service.records import Frame


def sustained_fps(done_at: list[float]) -> float:
    """Frames per second between the first and the last completion time (seconds)."""
    if len(done_at) < 2 or done_at[-1] <= done_at[0]:
        return float("nan")
    return (len(done_at) - 1) / (done_at[-1] - done_at[0])


def _perception_alone(pipeline: Any, frames: list[Frame]) -> dict[str, Any]:
    done_at, ms = [], []
    for frame in frames:
        t = time.perf_counter()
        pipeline.process(frame)
        done_at.append(time.perf_counter())
        ms.append((done_at[-1] - t) * 1e3)
    return {"frames_per_s": sustained_fps(done_at), "p50_ms": float(np.percentile(ms, 50))}


def _whole_worker(store: Any, pipeline: Any, mapping: Any, frames: list[Frame], depth: int) -> dict[str, Any]:
    from service.worker import Worker, WorkerOptions

    done_at: list[float] = []
    map_id = f"bench-worker-{uuid.uuid4().hex[:8]}"
    options = WorkerOptions(pipeline_depth=depth, on_commit=lambda _i: done_at.append(time.perf_counter()))
    try:
        report = Worker(store, map_id, pipeline, mapping, options).run(frames)
    finally:
        store.delete_map(map_id)
    fresh, backend = report.freshness_ms, report.backend_ms
    return {
        "pipeline_depth": depth,
        "frames_per_s": sustained_fps(done_at),
        "frames_committed": report.frames_committed,
        "objects": report.objects,
        "freshness_p50_ms": float(np.percentile(fresh, 50)),
        "freshness_p95_ms": float(np.percentile(fresh, 95)),
        "backend_p50_ms": float(np.percentile(backend, 50)),
        "backend_p95_ms": float(np.percentile(backend, 95)),
        "perception_in_worker_p50_ms": float(np.percentile(report.stage_ms["perception"], 50)),
    }


def _frames(source: str | None, n: int, size: tuple[int, int], tmp: Path) -> tuple[str, list[Frame]]:
    from service.sources import open_source

    if source is None:
        from service.sources.sim import generate

        w, h = size
        generate(tmp / "seq", seed=11, frames=n + 1, width=w, height=h, noise=1)
        label = f"a generated sequence (seed 11, noise 1, {w}x{h})"
        source = f"sim:{tmp / 'seq'}"
    else:
        label = source
    frames: list[Frame] = []
    for frame in open_source(source):
        frames.append(frame)
        if len(frames) == n + 1:
            break
    return label, frames


def run(
    *,
    preset: str = "offline",
    frames: int = 24,
    size: tuple[int, int] = (640, 480),
    source: str | None = None,
    depth: int = 2,
    serial: bool = True,
    json_path: Path | None = None,
) -> dict[str, Any]:
    """Run the benchmark, print its table, return (and write) its figures."""
    from service.mapping.config import load_mapping_config
    from service.runtime import Runtime
    from service.worker import build_pipeline

    probe_before = speed_probe_s()
    pipeline = build_pipeline(preset)
    mapping = load_mapping_config(None, preset)
    with tempfile.TemporaryDirectory(prefix="ssg-bench-worker-") as tmp:
        used, seq = _frames(source, frames, size, Path(tmp))
    pipeline.process(seq[0])  # warm-up: lazy model loads, first-call allocations
    seq = seq[1:]
    figures: dict[str, Any] = {
        "preset": preset,
        "source": used,
        "frames": len(seq),
        "speed_probe_before": probe_before,
    }
    alone = [_perception_alone(pipeline, seq)]
    with Runtime.open() as runtime:
        store = runtime.store()
        workers = [_whole_worker(store, pipeline, mapping, seq, depth)]
        if serial:
            workers.append(_whole_worker(store, pipeline, mapping, seq, 0))
    alone.append(_perception_alone(pipeline, seq))
    perception_fps = float(np.mean([a["frames_per_s"] for a in alone]))
    figures.update(
        perception_alone=alone,
        perception_frames_per_s=perception_fps,
        worker=workers[0],
        worker_frames_per_s=workers[0]["frames_per_s"],
        ratio=workers[0]["frames_per_s"] / perception_fps,
        freshness_p50_ms=workers[0]["freshness_p50_ms"],
        freshness_p95_ms=workers[0]["freshness_p95_ms"],
        speed_probe_after=speed_probe_s(),
    )
    if serial:
        figures["serial_worker"] = workers[1]
        figures["serial_ratio"] = workers[1]["frames_per_s"] / perception_fps
    _print(figures)
    write_json(json_path, "worker", figures)
    return figures


def _print(f: dict[str, Any]) -> None:
    rows: list[list[Any]] = [
        [f"perception alone (run {i + 1})", a["frames_per_s"], "", "", "", ""]
        for i, a in enumerate(f["perception_alone"])
    ]
    for key, name in (("worker", "whole worker, pipelined"), ("serial_worker", "whole worker, serial")):
        if key in f:
            w = f[key]
            ratio = f["ratio"] if key == "worker" else f["serial_ratio"]
            rows.append(
                [
                    name,
                    w["frames_per_s"],
                    ratio,
                    w["freshness_p50_ms"],
                    w["freshness_p95_ms"],
                    w["backend_p95_ms"],
                ]
            )
    print_table(
        f"ssg bench worker ({f['preset']} preset, {f['frames']} frames of {f['source']}; frames/s sustained)",
        ["run", "frames/s", "x perception", "freshness p50 ms", "p95 ms", "backend p95 ms"],
        rows,
    )
    print(f"\nratio (pipelined worker / perception alone): {f['ratio']:.2f}  (target >= 0.9)")
    b, a = f["speed_probe_before"], f["speed_probe_after"]
    print(
        f"speed probe before / after: python loop {b['python_loop_s']:.2f} / {a['python_loop_s']:.2f} s, "
        f"numpy sort {b['numpy_sort_s']:.2f} / {a['numpy_sort_s']:.2f} s"
    )
