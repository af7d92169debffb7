"""``ssg bench store``: commit latency per frame as the map grows, batched vs naive writes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_store(
    objects: Annotated[int, typer.Option(help="Grow the map to this many objects.")] = 10_000,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
    dim: Annotated[
        int, typer.Option(help="Embedding dimension (must match the database's vector index).")
    ] = 512,
    new_per_frame: Annotated[
        int, typer.Option(help="New objects per frame of 30 segments; the rest re-observe existing objects.")
    ] = 20,
    revisit_window: Annotated[
        int | None, typer.Option(help="Re-observe only among the newest N objects (default: all).")
    ] = None,
) -> None:
    """Per-frame commit latency (p50, p95) at several map sizes, and the naive one-query-per-node baseline.

    Uses NEO4J_URI when set, else the project's local Neo4j (started when not running). Writes a dedicated
    map and deletes it afterwards.
    """
    from service.bench.store import main

    if objects < 100:
        raise typer.BadParameter("--objects must be at least 100")
    if not 0 <= new_per_frame <= 30:
        raise typer.BadParameter("--new-per-frame must be between 0 and 30 (segments per frame)")
    main(objects, json_path, dim, new_per_frame, revisit_window)
