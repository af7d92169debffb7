"""``ssg bench pipeline``: per-stage latency and frames/s of the offline preset, DBSCAN against open3d/sklearn."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_pipeline(
    source: Annotated[
        str | None, typer.Option("--source", help="sim:DIR to use; default: generate 640x480")
    ] = None,
    frames: Annotated[
        int, typer.Option("--frames", min=1, help="Timed frames (one more is the warm-up)")
    ] = 8,
    threads: Annotated[
        int, typer.Option("--threads", min=0, help="torch CPU threads (0: all cores; see torch_threads)")
    ] = 1,
    preset: Annotated[list[str] | None, typer.Option("--preset", help="Presets to time (repeatable)")] = None,
    size: Annotated[
        list[str] | None,
        typer.Option("--size", help="Generated frame size WIDTHxHEIGHT (repeatable; default 640x480)"),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Config override KEY=VALUE, dotted (segmenter.image_size=512); repeatable"
        ),
    ] = None,
    dbscan: Annotated[
        bool, typer.Option("--dbscan/--no-dbscan", help="Compare DBSCAN implementations too")
    ] = True,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
) -> None:
    """Per-stage latency of presets (offline) at frame sizes (640x480), frames/s end to end, DBSCAN speed-ups."""
    import os

    # Before torch loads OpenMP: idle threads sleep instead of spinning, which on a shared machine turns
    # --threads 2 from 7x slower than one thread into about as fast.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from service.bench.pipeline import main

    main(source, frames, json_path, threads, preset or ["offline"], size, dbscan, set_)
