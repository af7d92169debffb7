"""``ssg map``: the worker. Frames -> perception -> association -> one Neo4j transaction per frame."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from service.cli.source_options import DepthScale, End, FormatOption, Start, Stride


def map_command(
    source: Annotated[
        str,
        typer.Option(
            "--source",
            help="FORMAT:PATH (sim, tum, replica, scannet, 3rscan, rosbag), a dataset path, or spool:MAP_ID "
            "for the frames ingested through the API.",
        ),
    ],
    map_id: Annotated[str, typer.Option("--map-id", help="The map to write (created on first use).")],
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="Perception preset: offline (CPU, shipped weights), mobilesam (CPU, MobileSAM), paper, oracle.",
        ),
    ] = "offline",
    config: Annotated[
        Path | None,
        typer.Option("--config", help="TOML/JSON/YAML file with 'pipeline' and/or 'mapping' sections."),
    ] = None,
    frames: Annotated[
        int | None, typer.Option("--frames", min=1, help="Stop after this many frames of the source.")
    ] = None,
    name: Annotated[str, typer.Option("--name", help="Human-readable name of a new map.")] = "",
    follow: Annotated[
        bool, typer.Option("--follow", help="With spool:MAP_ID, keep waiting for new frames.")
    ] = False,
    lease_ttl: Annotated[
        float, typer.Option("--lease-ttl", min=0.5, help="Seconds the writer lease lives between renewals.")
    ] = 30.0,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
    stride: Stride = 1,
    start: Start = 0,
    end: End = None,
    depth_scale: DepthScale = None,
    option: FormatOption = None,
) -> None:
    """Map a source into a map, resuming after its last committed frame (safe to kill and run again).

    The source options are those of ``ssg inspect``: check a recording there, then map it with the same ones.
    """
    from service.mapping.config import load_mapping_config
    from service.runtime import Runtime
    from service.sources import SourceOptions
    from service.worker import (
        Worker,
        WorkerOptions,
        WorkerReport,
        build_pipeline,
        open_frames,
        with_retry,
    )

    options = WorkerOptions(name=name, lease_ttl_s=lease_ttl, frames=frames, progress=progress)
    mapping = load_mapping_config(config)
    pipeline = build_pipeline(preset, config)
    source_options = SourceOptions.from_cli(
        stride=stride, start=start, end=end, depth_scale=depth_scale, option=option
    )
    source_frames = open_frames(source, follow=follow, options=source_options)
    report = WorkerReport(map_id=map_id)
    with with_retry(Runtime.open, "connect", options.retry, report) as runtime:
        Worker(runtime.store(), map_id, pipeline, mapping, options, report).run(source_frames)
    typer.echo(report.summary())
