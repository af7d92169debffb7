"""``ssg bench fleet``: N writer processes (one map each) into one Neo4j under API load, against one writer."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_fleet(
    writers: Annotated[
        int, typer.Option("--writers", min=1, max=64, help="Writer processes, one map each.")
    ] = 8,
    frames: Annotated[int, typer.Option("--frames", min=2, help="Frames each writer maps.")] = 40,
    clients: Annotated[int, typer.Option("--clients", min=1, help="Concurrent API clients.")] = 16,
    idle: Annotated[float, typer.Option("--idle", min=1.0, help="Seconds of the idle API phase.")] = 15.0,
    writer_nice: Annotated[
        int,
        typer.Option(
            "--writer-nice",
            help="Each writer process lowers its CPU priority by this (0..19), as ssg map --nice.",
        ),
    ] = 0,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
) -> None:
    """Aggregate frames/s of N writers against 1, commit p50/p95, lost/duplicated frames, API text p95."""
    from service.bench.fleet import run
    from service.config import get_settings

    run(
        get_settings(),
        writers=writers,
        frames=frames,
        clients=clients,
        idle_s=idle,
        writer_nice=writer_nice,
        json_path=json_path,
    )
