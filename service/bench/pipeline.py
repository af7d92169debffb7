"""``ssg bench pipeline``: per-stage latency of the presets (offline by default) at the given frame sizes
(640x480 by default) on this CPU, frames per second end to end, and the batched torch DBSCAN against open3d's ``cluster_dbscan`` and scikit-learn's ``DBSCAN``
run per segment on the same points of real generated frames."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.bench.report import print_table, write_json


def _best(fn: Any, repeat: int) -> float:
    """Best wall time of ``repeat`` runs (seconds)."""
    return _best_both(fn, repeat)[0]


def _best_both(fn: Any, repeat: int) -> tuple[float, float]:
    """Best wall and best process CPU time of ``repeat`` runs (seconds): on a shared machine the CPU time is
    the steadier figure."""
    best_w = best_c = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best_w = min(best_w, time.perf_counter() - t0)
        best_c = min(best_c, time.process_time() - c0)
    return best_w, best_c


def _canon(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered by first appearance (noise stays -1), to compare clusterings."""
    out = np.full(labels.shape, -1, np.int64)
    seen: dict[int, int] = {}
    for i, lbl in enumerate(labels.tolist()):
        if lbl >= 0:
            out[i] = seen.setdefault(lbl, len(seen))
    return out


def dbscan_comparison(
    batches: list[tuple[np.ndarray, np.ndarray]],
    eps: float,
    min_points: int,
    repeat: int = 3,
    device: str = "cpu",
) -> dict[str, float]:
    """Seconds per frame (best of ``repeat``) of each implementation on the same per-frame segment points."""

    t: dict[str, float] = {}

    def add(name: str, fn: Any, rep: int) -> None:
        w, c = _best_both(fn, rep)
        t[name + "_ms"] = t.get(name + "_ms", 0.0) + w
        t[name + "_cpu_ms"] = t.get(name + "_cpu_ms", 0.0) + c

    agree = total = kept_agree = 0
    for pts, seg in batches:
        a, n_pts, k = _compare_batch(pts, seg, eps, min_points, repeat, device, add)
        agree, total, kept_agree = agree + a, total + n_pts, kept_agree + k
    n = max(len(batches), 1)
    out = {k: v / n * 1000.0 for k, v in t.items()}
    for name in ("cells", "torch", "torch_grid"):
        out[f"speedup_{name}_vs_open3d"] = (
            t["open3d_ms"] / t[name + "_ms"] if t.get(name + "_ms") else float("nan")
        )
        out[f"speedup_{name}_vs_open3d_cpu"] = (
            t["open3d_cpu_ms"] / t[name + "_cpu_ms"] if t.get(name + "_cpu_ms") else float("nan")
        )
    out["speedup_torch_vs_sklearn"] = t["sklearn_ms"] / t["torch_ms"] if t.get("torch_ms") else float("nan")
    return out | {
        "label_agreement_with_sklearn": agree / total if total else float("nan"),
        "kept_agreement_cells_vs_points": kept_agree / total if total else float("nan"),
        "points_per_frame": float(np.mean([len(b[0]) for b in batches])) if batches else 0.0,
        "segments_per_frame": float(np.mean([len(np.unique(b[1])) for b in batches])) if batches else 0.0,
    }


def _compare_batch(
    pts: np.ndarray, seg: np.ndarray, eps: float, min_points: int, repeat: int, device: str, add: Any
) -> tuple[int, int, int]:
    """Time each implementation on one frame's points (``add(name, fn, repeat)``); returns the points whose
    label agrees with sklearn's, the points, and those kept alike by the cell and the exact filter."""
    import open3d as o3d
    import torch
    from sklearn.cluster import DBSCAN

    from service.pipeline.dbscan import cell_dbscan, dbscan, keep_largest_clusters

    order = np.argsort(seg, kind="stable")
    pts, seg = pts[order], seg[order]
    bounds = np.searchsorted(seg, np.unique(seg))
    parts = np.split(np.arange(len(seg)), bounds[1:])
    p_t = torch.from_numpy(pts).to(device)
    s_t = torch.from_numpy(seg).to(device)

    def run_ours(p_t: Any = p_t, s_t: Any = s_t) -> Any:
        out = dbscan(p_t, eps, min_points, s_t)
        if out.is_cuda:
            torch.cuda.synchronize()
        return out

    def run_cells(p_t: Any = p_t, s_t: Any = s_t) -> Any:
        out = cell_dbscan(p_t, eps, min_points, s_t)
        if out.is_cuda:
            torch.cuda.synchronize()
        return out

    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[ix].astype(np.float64))) for ix in parts]

    def run_o3d(clouds: list[Any] = clouds) -> None:
        for c in clouds:
            c.cluster_dbscan(eps, min_points)

    def run_sk(parts: list[np.ndarray] = parts, pts: np.ndarray = pts) -> list[np.ndarray]:
        return [DBSCAN(eps=eps, min_samples=min_points).fit(pts[ix]).labels_ for ix in parts]

    def run_grid(p_t: Any = p_t, s_t: Any = s_t) -> Any:
        return dbscan(p_t, eps, min_points, s_t, neighbours="grid")

    run_ours()  # warm-up (allocations, CUDA context)
    run_cells()
    add("cells", run_cells, repeat)
    add("torch", run_ours, repeat)
    add("torch_grid", run_grid, repeat)
    add("open3d", run_o3d, repeat)
    add("sklearn", run_sk, 1)
    mine = run_ours().cpu().numpy()
    agree = sum(int((_canon(mine[ix]) == _canon(ref)).sum()) for ix, ref in zip(parts, run_sk(), strict=True))
    # The flying-pixel filter's purpose: which points survive, cells against exact point DBSCAN.
    keep_cells = keep_largest_clusters(run_cells(), s_t).cpu().numpy()
    keep_exact = keep_largest_clusters(run_ours(), s_t).cpu().numpy()
    return agree, len(seg), int((keep_cells == keep_exact).sum())


def _parse_size(text: str) -> tuple[int, int]:
    from service.errors import InvalidInput

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InvalidInput(f"--size must be WIDTHxHEIGHT (e.g. 640x480), got {text!r}") from None
    if w < 16 or h < 16:
        raise InvalidInput(f"--size must be at least 16x16, got {text!r}")
    return w, h


def override(config: Any, assignments: list[str]) -> Any:
    """The pipeline config with ``dotted.key=value`` assignments applied (values parsed as JSON, else kept
    as text), validated again: ``segmenter.image_size=512``.

    Raises:
        InvalidInput: an assignment without ``=``, a key that does not exist, or a value the config refuses.
    """
    from service.pipeline.config import PipelineConfig

    return PipelineConfig.parse(assign(config.model_dump(mode="json"), assignments), where="--set")


def assign(data: dict[str, Any], assignments: list[str], what: str = "pipeline") -> dict[str, Any]:
    """``data`` (a config dumped as JSON types) with ``dotted.key=value`` assignments applied in place.

    Raises:
        InvalidInput: an assignment without ``=`` or a key that does not exist.
    """
    import json

    from service.errors import InvalidInput

    for a in assignments:
        key, eq, raw = a.partition("=")
        if not eq or not key:
            raise InvalidInput(f"--set wants KEY=VALUE (e.g. segmenter.image_size=512), got {a!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise InvalidInput(f"--set {a!r}: {part!r} is not a section of the {what} config")
            node = node[part]
        if parts[-1] not in node:
            raise InvalidInput(f"--set {a!r}: no key {parts[-1]!r} there; expected one of {sorted(node)}")
        node[parts[-1]] = value
    return data


def time_presets(
    all_frames: list[Any], presets: list[str], threads: int, assignments: list[str] | None = None
) -> tuple[dict[str, Any], list[list[Any]], Any]:
    """Per-stage mean milliseconds and frames/s of each preset over ``all_frames`` (the first is the
    warm-up). A segmenter that records its own steps (``last_timings_ms``: MobileSAM's encoder, prompts,
    decoder...) has them reported as ``segment.<step>``. Returns the figures, the table rows and the first
    preset's pipeline."""
    from service.pipeline.config import preset
    from service.pipeline.pipeline import Pipeline

    figures: dict[str, Any] = {}
    rows: list[list[Any]] = []
    first = None
    for name in presets:
        cfg = override(preset(name), assignments or []).model_copy(update={"torch_threads": threads})
        pipe = Pipeline.from_config(cfg)
        first = first or pipe
        pipe.process(all_frames[0])  # warm-up
        stage_ms: dict[str, list[float]] = {}
        segs = []
        t0, c0 = time.perf_counter(), time.process_time()
        for fr in all_frames[1:]:
            g = pipe.process(fr)
            segs.append(len(g.segments))
            for k, v in g.timings_ms:
                stage_ms.setdefault(k, []).append(v)
            for k, v in getattr(pipe.segmenter, "last_timings_ms", {}).items():
                stage_ms.setdefault(f"segment.{k}", []).append(v)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        n = len(all_frames) - 1
        h, w = all_frames[0].height, all_frames[0].width
        stages = {k: float(np.mean(v)) for k, v in stage_ms.items()}
        figures[name] = {
            "fps": n / wall,
            "cpu_ms_per_frame": cpu / n * 1000.0,
            "fps_by_cpu_time": n / cpu if cpu > 0 else float("nan"),
            "stage_ms_mean": stages,
            "segments_mean": float(np.mean(segs)),
            "size": [w, h],
        }
        rows += [[name, f"{w}x{h}", k, v] for k, v in stages.items()]
        rows.append([name, f"{w}x{h}", "frames/s (wall)", n / wall])
        rows.append([name, f"{w}x{h}", "CPU ms/frame (process time)", figures[name]["cpu_ms_per_frame"]])
        rows.append([name, f"{w}x{h}", "segments/frame", figures[name]["segments_mean"]])
    return figures, rows, first


def main(
    source: str | None,
    frames: int,
    json_path: Path | None,
    threads: int,
    presets: list[str],
    sizes: list[str] | None = None,
    dbscan: bool = True,
    assignments: list[str] | None = None,
) -> dict[str, Any]:
    """Times each preset at each size (generated frames, seed 11, noise 1) or on ``source``; with
    ``dbscan``, compares DBSCAN implementations on the first preset's segment points (first size)."""
    import torch

    from service.errors import InvalidInput
    from service.sources import open_source

    torch.set_num_threads(threads or 1)
    size_list = [_parse_size(s) for s in (sizes or ["640x480"])]
    figures: dict[str, Any] = {
        "source": source,
        "threads": threads,
        "frames": frames,
        "set": assignments or [],
    }
    rows: list[list[Any]] = []
    dbscan_batches: list[tuple[np.ndarray, np.ndarray]] = []
    eps, mp = 0.05, 5
    with tempfile.TemporaryDirectory(prefix="ssg-bench-pipeline-") as tmp:
        runs: list[tuple[str, str]] = []
        if source is None:
            from service.sources.sim import generate

            for w, h in size_list:
                t0 = time.perf_counter()
                out = Path(tmp) / f"seq{w}x{h}"
                generate(out, seed=11, frames=frames + 1, width=w, height=h, noise=1)
                print(f"generated {frames + 1} frames at {w}x{h} in {time.perf_counter() - t0:.1f} s")
                runs.append((f"{w}x{h}", f"sim:{out}"))
        else:
            runs.append(("source", source))
        for key, src in runs:
            all_frames = list(open_source(src))[: frames + 1]
            if len(all_frames) < 2:
                raise InvalidInput(f"{src} has {len(all_frames)} frames; the benchmark needs at least 2")
            per_size, size_rows, pipe = time_presets(all_frames, presets, threads, assignments)
            rows += size_rows
            if len(runs) == 1 and source is not None:
                figures.update(per_size)  # one source: figures keyed by preset, as before
            else:
                figures[key] = per_size
                if key == runs[0][0]:
                    figures.update(per_size)  # the first size also at the top level (README, older readers)
            if dbscan and not dbscan_batches and pipe is not None:
                dbscan_batches = [pipe.dbscan_input(fr) for fr in all_frames[1:]]
                eps, mp = pipe.config.dbscan.eps, pipe.config.dbscan.min_points
        print_table(
            f"pipeline per stage, torch threads={threads}", ["preset", "size", "stage", "ms (mean)"], rows
        )
        if dbscan_batches:
            _dbscan_report(figures, dbscan_batches, eps, mp)
    write_json(json_path, "pipeline", figures)
    return figures


def _dbscan_report(
    figures: dict[str, Any], batches: list[tuple[np.ndarray, np.ndarray]], eps: float, mp: int
) -> None:
    d = dbscan_comparison(batches, eps, mp)
    figures["dbscan"] = d | {"eps": eps, "min_points": mp}
    print_table(
        f"DBSCAN per frame (eps={eps}, min_points={mp}; same segment points; torch batched, others per segment)",
        ["implementation", "ms/frame", "CPU ms/frame", "open3d / this (wall)", "open3d / this (CPU)"],
        [
            [
                label,
                d[key + "_ms"],
                d[key + "_cpu_ms"],
                d["open3d_ms"] / d[key + "_ms"],
                d["open3d_cpu_ms"] / d[key + "_cpu_ms"],
            ]
            for label, key in (
                ("cells of side eps, 26-neighbourhood (pipeline default)", "cells"),
                ("exact points, kd-tree pairs (auto on CPU)", "torch"),
                ("exact points, voxel-grid pairs (CUDA path)", "torch_grid"),
                ("open3d cluster_dbscan", "open3d"),
                ("sklearn DBSCAN", "sklearn"),
            )
        ],
    )
    print(
        f"points/frame {d['points_per_frame']:.0f}, segments/frame {d['segments_per_frame']:.1f}; exact "
        f"labels equal to sklearn's (up to renumbering) on {100 * d['label_agreement_with_sklearn']:.2f} % "
        f"of points; kept/dropped by cells as by exact point DBSCAN on "
        f"{100 * d['kept_agreement_cells_vs_points']:.2f} %"
    )
