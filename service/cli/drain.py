"""``ssg drain``: a worker for every map of the ingest spool, sharing the maps with other draining workers."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli.map import ConfigFile, ConnectTimeout, LeaseTtl, LogLevel, Nice, PipelineDepth, Preset


def drain_command(
    preset: Preset = "offline",
    config: ConfigFile = None,
    follow: Annotated[
        bool,
        typer.Option(
            "--follow", help="Keep waiting for new frames (a service); else stop when none is left."
        ),
    ] = False,
    turn_frames: Annotated[
        int,
        typer.Option(
            "--turn-frames",
            min=0,
            help="Frames of one map per turn before giving it back to the other maps (0: until it goes quiet).",
        ),
    ] = 64,
    idle: Annotated[
        float,
        typer.Option("--idle", min=0.0, help="Give a map back after this many seconds without a new frame."),
    ] = 5.0,
    lease_ttl: LeaseTtl = 30.0,
    pipeline_depth: PipelineDepth = 2,
    log_level: LogLevel = "info",
    connect_timeout: ConnectTimeout = 30.0,
    nice: Nice = None,
) -> None:
    """Map the frames waiting in the ingest spool, map by map (all with one --preset), one writer lease per map.

    Start as many as you like (``docker compose up --scale worker=N``): each takes a map with frames waiting
    whose lease is free, maps up to --turn-frames of them, gives the map back and takes the next, so N workers
    map N maps side by side and none waits behind another. On SIGTERM the current turn stops and gives its
    lease back; the next worker resumes the map after its last committed frame.
    """
    from service.cli.map import configure_logging, lower_priority_first
    from service.dispatch import DrainOptions
    from service.worker import WorkerOptions

    configure_logging(log_level)
    lower_priority_first(nice)
    d = DrainOptions(follow=follow, turn_frames=turn_frames or None, idle_s=idle)
    options = WorkerOptions(lease_ttl_s=lease_ttl, progress=False, pipeline_depth=pipeline_depth)
    _drain(preset, config, d, options, connect_timeout)


def _drain(preset: str, config: Path | None, d: Any, options: Any, connect_timeout: float) -> None:
    """Connect (failing after ``connect_timeout``), build the pipeline once, drain, print the summary."""
    from service.cli.map import _connect, _summary_on_stop, log
    from service.config import get_settings
    from service.dispatch import DrainReport, drain
    from service.mapping.config import load_mapping_config
    from service.mapping.up_axis import resolve_up
    from service.worker import WorkerReport, build_pipeline

    mapping = load_mapping_config(config, preset)
    # Spooled frames carry no format: the up axis is the configured one, else +z (as ``ssg map spool:MAP``).
    mapping = mapping.model_copy(update={"up": resolve_up(mapping.up)})
    spool_dir = get_settings().api.spool_dir
    report = DrainReport()
    with _summary_on_stop(report), _connect(connect_timeout, WorkerReport(map_id="*")) as runtime:
        log.info(
            "draining the spool %s with preset %s%s; Neo4j %s, database %s",
            spool_dir,
            preset,
            " (following)" if d.follow else "",
            runtime.uri,
            runtime.database,
        )
        pipeline = build_pipeline(preset, config, up=mapping.up)
        drain(runtime.store(), spool_dir, pipeline, mapping, options, d, report=report)
    typer.echo(report.summary())
