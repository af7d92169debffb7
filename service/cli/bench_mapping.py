"""``ssg bench mapping``: backend latency per frame as the map grows, worker RSS, quality and fps per preset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

_Views = Annotated[
    str,
    typer.Option(
        "--views",
        help="Where the timed frames look, comma-separated: 'random' (each at a random spot of the map, the worst "
        "case for eviction), 'walk' (a camera path through the map); each with every --eviction setting, in a "
        "process of its own when there are several runs.",
    ),
]


def bench_mapping(
    sizes: Annotated[
        str,
        typer.Option(
            "--sizes",
            help="Map sizes (objects) to time at, comma-separated; empty: no latency run.",
        ),
    ] = "1000,10000",
    segments: Annotated[int, typer.Option("--segments", min=1, help="Segments per timed frame.")] = 30,
    frames: Annotated[int, typer.Option("--frames", min=5, help="Timed frames at each size.")] = 60,
    commit: Annotated[
        bool,
        typer.Option(
            "--commit/--no-commit",
            help="Also commit each frame to Neo4j (one transaction each).",
        ),
    ] = True,
    voxel_size: Annotated[
        float,
        typer.Option("--voxel-size", help="Voxel size of the synthetic frames (m)."),
    ] = 0.02,
    quality: Annotated[
        list[Path] | None,
        typer.Option(
            "--quality",
            help="Generated sequence (ssg sim) to score greedy / active / full merge on.",
        ),
    ] = None,
    presets: Annotated[
        str,
        typer.Option(
            "--presets",
            help="Presets for quality and end-to-end frames/s, comma-separated.",
        ),
    ] = "oracle,offline",
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the figures to this JSON file.")
    ] = None,
    eviction: Annotated[
        str,
        typer.Option(
            "--eviction",
            help="mapping.eviction.after_frames of each latency run, comma-separated ('off': everything in "
            "memory; 'N:C': after N frames with mapping.eviction.cache_mib C, else the default); with more than "
            "one, each runs in a process of its own (its own peak RSS).",
        ),
    ] = "off",
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Config override of the quality runs, KEY=VALUE dotted: mapping.KEY for the mapping config "
            "(mapping.prune.enabled=true), any other KEY for the presets' pipeline config "
            "(segmenter.max_proposals=64); repeatable",
        ),
    ] = None,
    read_ahead: Annotated[
        bool,
        typer.Option(
            "--read-ahead/--no-read-ahead",
            help="mapping.eviction.read_ahead: start each timed frame (its evicted objects read back) while the "
            "frame before commits, as the worker then does when perception is ahead (Mapper.prefetch).",
        ),
    ] = False,
    views: _Views = "random",
) -> None:
    """Latency of association + refinement + predicates (+ commit) at ~30 segments/frame, RSS, quality."""
    from service.bench.report import write_json

    figures: dict[str, object] = {}
    wanted = [int(s) for s in sizes.split(",") if s.strip()]
    if wanted:  # an empty --sizes skips the latency part (quality only)
        runs = _runs(eviction, views)
        figures.update(_latency_figures(wanted, segments, frames, commit, voxel_size, runs, read_ahead))

    if quality:
        figures.update(_quality_figures(quality, presets, set_ or []))
    write_json(json_path, "mapping", figures)


Run = tuple[int | None, float | None, str]
"""A latency run: ``mapping.eviction.after_frames``, its ``cache_mib`` (None: the default), the views."""


def _runs(eviction: str, views: str) -> list[Run]:
    """The latency runs of ``--eviction`` and ``--views``: every setting with every views."""
    from service.bench.mapping import VIEWS

    settings: list[tuple[int | None, float | None]] = []
    for e in (e.strip() for e in eviction.split(",") if e.strip()):
        after, _, cache = e.partition(":")
        settings.append((None if after == "off" else int(after), float(cache) if cache else None))
    looks = [v.strip() for v in views.split(",") if v.strip()] or ["random"]
    bad = sorted(set(looks) - set(VIEWS))
    if bad:
        raise typer.BadParameter(f"--views: {bad} not among {list(VIEWS)}")
    return [(after, cache, look) for look in looks for after, cache in settings or [(None, None)]]


def _label(after: int | None, cache: float | None) -> str:
    if after is None:
        return "in memory"
    return f"eviction after {after}" + ("" if cache is None else f" (cache {cache:g} MiB)")


def _latency_figures(
    wanted: list[int],
    segments: int,
    frames: int,
    commit: bool,
    voxel_size: float,
    runs: list[Run],
    read_ahead: bool = False,
) -> dict[str, object]:
    """Run the latency part of ``ssg bench mapping`` once per (eviction setting, views), print its tables,
    return its figures (a run per process when there are several, so each peak RSS is its own)."""
    from service.bench.report import speed_probe_s

    probe_before = speed_probe_s()
    results = []
    for after, cache, look in runs:
        args = (wanted, segments, frames, commit, voxel_size, after, read_ahead, look, cache)
        if len(runs) == 1:
            results.append(_latency_run(*args))
            continue
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            results.append(pool.submit(_latency_run, *args).result())
    probe_after = speed_probe_s()
    for (after, cache, look), (points, rss_per_k, map_id) in zip(runs, results, strict=True):
        label = (
            _label(after, cache) + (", read ahead" if read_ahead else ", no read ahead") + f", {look} views"
        )
        _print_latency(points, rss_per_k, f"{map_id or '(no store)'}, {label}", voxel_size)
    _print_ratios(runs, [r[0] for r in results])
    _print_probes((("before", probe_before), ("after", probe_after)))
    figures: dict[str, object] = {
        "runs": [
            {
                "eviction_after_frames": after,
                "eviction_cache_mib": cache,
                "views": look,
                "latency": [p.__dict__ for p in points],
                "rss_mib_per_1000_objects": rss_per_k,
                "map_id": map_id,
            }
            for (after, cache, look), (points, rss_per_k, map_id) in zip(runs, results, strict=True)
        ],
        "speed_probe_s": {"before": probe_before, "after": probe_after},
        "read_ahead": read_ahead,
    }
    first = figures["runs"][0]  # type: ignore[index]
    figures.update(
        latency=first["latency"],
        rss_mib_per_1000_objects=first["rss_mib_per_1000_objects"],
        map_id=first["map_id"],
    )
    return figures


def _latency_run(
    wanted: list[int],
    segments: int,
    frames: int,
    commit: bool,
    voxel_size: float,
    after: int | None,
    read_ahead: bool = False,
    views: str = "random",
    cache_mib: float | None = None,
) -> tuple[list[Any], float, str | None]:
    """One latency run (its own map, deleted after): the points, RSS MiB per 1,000 objects, the map id."""
    import uuid

    from service.bench.mapping import latency
    from service.mapping.config import EvictionConfig, MappingConfig, PruneConfig

    store = None
    runtime = None
    map_id = f"bench-mapping-{uuid.uuid4().hex[:8]}"
    if commit:
        from service.runtime import Runtime

        runtime = Runtime.open()
        store = runtime.store()
    try:
        points, rss_per_k = latency(
            wanted,
            segments=segments,
            timed_frames=frames,
            store=store,
            map_id=map_id,
            voxel_size=voxel_size,
            # Growth frames see each object once: pruning of tentative objects would retire them all.
            config=MappingConfig(
                eviction=EvictionConfig(
                    after_frames=after,
                    read_ahead=read_ahead,
                    **({} if cache_mib is None else {"cache_mib": cache_mib}),
                ),
                prune=PruneConfig(enabled=False),
            ),
            full_merge=after is None,
            views=views,
        )
    finally:
        if store is not None:
            store.delete_map(map_id)  # a benchmark leaves no map behind (it would skew the vector index)
        if runtime is not None:
            runtime.close()
    return points, rss_per_k, map_id if commit else None


def _print_ratios(runs: list[Run], points: list[list[Any]]) -> None:
    """Peak RSS at the largest size over the smallest, per run; each eviction run's backend p95 over the
    in-memory run's with the same views at each size."""
    for (after, cache, look), pts in zip(runs, points, strict=True):
        if len(pts) >= 2:
            lo, hi = pts[0], pts[-1]
            print(
                f"{_label(after, cache)}, {look} views: peak RSS {hi.peak_rss_mb:.0f} MiB at {hi.objects} objects / "
                f"{lo.peak_rss_mb:.0f} MiB at {lo.objects} = {hi.peak_rss_mb / lo.peak_rss_mb:.2f}x"
            )
    memory = {look: pts for (after, _, look), pts in zip(runs, points, strict=True) if after is None}
    for (after, cache, look), pts in zip(runs, points, strict=True):
        if after is None or look not in memory:
            continue
        for b, p in zip(memory[look], pts, strict=False):
            print(
                f"{_label(after, cache)} / in memory, {look} views, at ~{b.objects} objects: backend (map + "
                f"commit) p95 {p.total_p95_ms:.1f} / {b.total_p95_ms:.1f} ms = {p.total_p95_ms / b.total_p95_ms:.2f}x; "
                f"backend CPU p50 {p.backend_cpu_p50_ms:.1f} / {b.backend_cpu_p50_ms:.1f} ms"
            )


def _quality_figures(quality: list[Path], presets: str, sets: list[str]) -> dict[str, object]:
    """Run the quality part of ``ssg bench mapping`` (each sequence x preset x refinement mode), print its table;
    ``sets``: ``mapping.KEY=VALUE`` overrides of the mapping config, other ``KEY=VALUE`` of the pipeline's."""
    from service.bench.mapping import perceive
    from service.bench.mapping import quality as quality_of
    from service.bench.queries import mapping_override
    from service.bench.report import print_table

    mapping_sets = [a for a in sets if a.startswith("mapping.")]
    mapping_override(mapping_sets)  # a bad assignment fails before any perception
    pipeline_sets = [a for a in sets if not a.startswith("mapping.")]

    qrows, qfig, fps = [], [], {}
    for seq in quality:
        for preset in [p.strip() for p in presets.split(",") if p.strip()]:
            graphs, spec, f = perceive(f"sim:{seq}", preset, sets=pipeline_sets)
            fps[f"{seq.name}:{preset}"] = f
            for r in quality_of(graphs, spec, seq, base=mapping_override(mapping_sets, preset)):
                r.update(sequence=str(seq), preset=preset, perception_fps=f, set=sets)
                qfig.append(r)
                qrows.append(
                    [
                        seq.name,
                        preset,
                        r["mode"],
                        r["objects"],
                        r["f1@0.5"],
                        r["voxel_f1@0.5"],
                        r["over_segmented"],
                        r["under_segmented"],
                        r["merges"],
                        r["pruned"],
                        r["refinement_ms_total"],
                        r["mapping_ms_total"],
                        r["mapping_ms_p95"],
                    ]
                )
    print()
    print_table(
        "association quality (instance F1 at IoU 0.5 on the seen surface; by voxels beside it) per refinement mode",
        [
            "sequence",
            "preset",
            "mode",
            "objects",
            "F1@0.5",
            "voxel F1",
            "over",
            "under",
            "merges",
            "pruned",
            "refine ms",
            "map ms total",
            "map p95",
        ],
        qrows,
    )
    print("perception frames/s: " + ", ".join(f"{k} {v:.2f}" for k, v in fps.items()))
    return {"quality": qfig, "perception_fps": fps}


def _print_latency(points: list[Any], rss_per_k: float, map_label: str, voxel_size: float) -> None:
    import os

    from service.bench.report import print_table

    rows = [
        [
            p.objects,
            round(p.segments_per_frame, 1),
            p.mapping_p50_ms,
            p.mapping_p95_ms,
            p.mapping_cpu_p50_ms,
            p.mapping_cpu_p95_ms,
            "-" if p.commit_p50_ms is None else p.commit_p50_ms,
            "-" if p.commit_p95_ms is None else p.commit_p95_ms,
            p.total_p50_ms,
            p.total_p95_ms,
            round(p.rss_mb),
            round(p.peak_rss_mb),
            p.in_memory,
            round(p.read_back_per_frame, 1),
            p.stage_p50_ms.get("stage2", 0.0),
            "-" if p.full_merge_ms is None else p.full_merge_ms,
        ]
        for p in points
    ]
    print_table(
        f"backend latency per frame (ms), map {map_label}, voxel {voxel_size} m",
        [
            "objects",
            "seg/frame",
            "map p50",
            "map p95",
            "map cpu p50",
            "map cpu p95",
            "commit p50",
            "commit p95",
            "total p50",
            "total p95",
            "RSS MiB",
            "peak RSS",
            "in memory",
            "read back/frame",
            "active refine p50",
            "full merge pass",
        ],
        rows,
    )

    for p in points:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in p.stage_p50_ms.items())
        print(
            f"at {p.objects} objects: stage p50 ms {stages}; backend CPU p50 / p95 {p.backend_cpu_p50_ms:.1f} / "
            f"{p.backend_cpu_p95_ms:.1f} ms; {p.read_ahead_frames} of {p.frames} frames started ahead; "
            f"{p.cache_hits_per_frame:.1f} of {p.read_back_per_frame:.1f} objects a frame read back from the cache "
            f"of evicted objects ({p.cache_mib:.1f} MiB held)"
        )
        if p.commit_stage_p50_ms:
            parts = ", ".join(
                f"{k} {v:.1f} / {p.commit_stage_p95_ms[k]:.1f}" for k, v in p.commit_stage_p50_ms.items()
            )
            print(f"commit at {p.objects} objects, p50 / p95 ms: {parts}")
        if p.index_passes:
            print(
                f"vector-index copies at {p.objects} objects, off the commit path: {p.index_passes} background "
                f"transactions over {p.frames} frames, p50 {p.index_pass_p50_ms:.1f} ms, "
                f"{p.index_objects_per_pass:.1f} objects each"
            )
    print(f"worker RSS growth: {rss_per_k:.1f} MiB per 1,000 objects; load average {os.getloadavg()[0]:.1f}")


def _print_probes(probes: tuple[tuple[str, dict[str, float]], ...]) -> None:
    print(
        "machine speed probe (s; a pure-Python loop of 10^7 steps, a numpy sort of 2M int64; lower is faster): "
        + ", ".join(f"{when} {p['python_loop_s']:.2f} / {p['numpy_sort_s']:.3f}" for when, p in probes)
        + "; compare runs only at similar probes"
    )
