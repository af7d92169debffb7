"""``ssg bench worker``: perception alone against the whole pipelined worker on the same frames."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_worker(
    preset: Annotated[str, typer.Option("--preset", help="Perception preset.")] = "offline",
    frames: Annotated[
        int, typer.Option("--frames", min=4, help="Timed frames (one more is the warm-up).")
    ] = 24,
    size: Annotated[str, typer.Option("--size", help="Generated frame size WIDTHxHEIGHT.")] = "640x480",
    source: Annotated[
        str | None, typer.Option("--source", help="FORMAT:PATH to use instead of a generated sequence.")
    ] = None,
    depth: Annotated[
        int, typer.Option("--depth", min=1, help="Frames the perception thread runs ahead at most.")
    ] = 2,
    serial: Annotated[
        bool, typer.Option("--serial/--no-serial", help="Also time the serial worker (pipeline depth 0).")
    ] = True,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
) -> None:
    """Sustained frames/s of perception alone and of the whole worker, their ratio, freshness p50/p95."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP (see bench pipeline)
    from service.bench.pipeline import _parse_size
    from service.bench.worker import run

    run(
        preset=preset,
        frames=frames,
        size=_parse_size(size),
        source=source,
        depth=depth,
        serial=serial,
        json_path=json_path,
    )
