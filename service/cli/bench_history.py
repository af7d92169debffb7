"""``ssg bench history``: the cost of "as of frame n" reads against the plain listing."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_history(
    frames: Annotated[int, typer.Option(min=4, help="Frames of the synthetic map.")] = 40,
    repeats: Annotated[int, typer.Option(min=1, help="Sequential reads per measure.")] = 30,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic stand-in pipeline.")] = 5,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
) -> None:
    """Listing now, as of several frames, and the observed cells as of the middle frame (p50, p95).

    Uses NEO4J_URI when set, else the project's local Neo4j. Writes the map bench-history and deletes it.
    """
    from service.bench.history import main

    main(frames, repeats, seed, json_path)
