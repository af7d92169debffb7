"""``ssg bench api``: text-query and Cypher latency through HTTP, and a bounded 32-client loopback load run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_api(
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the figures to this JSON file.")
    ] = None,
    duration: Annotated[float, typer.Option(help="Seconds of the load run (at most 600).")] = 60.0,
    clients: Annotated[int, typer.Option(help="Concurrent clients of the load run.")] = 32,
    queries: Annotated[int, typer.Option(help="Sequential queries per latency measure.")] = 200,
    sizes: Annotated[str, typer.Option(help="Comma-separated map sizes (objects).")] = "1000,10000",
    keep: Annotated[bool, typer.Option(help="Keep the bench maps (bench-api-N) for the next run.")] = False,
) -> None:
    """Latency p50/p95 of text queries at each map size and of a Cypher lookup by id; load run throughput."""
    from service.bench.api import run
    from service.config import get_settings
    from service.errors import InvalidInput

    try:
        size_list = tuple(int(s) for s in sizes.split(",") if s.strip())
    except ValueError as exc:
        raise InvalidInput(f"--sizes must be integers separated by commas, got {sizes!r}") from exc
    if not size_list or any(n < 16 or n > 100_000 for n in size_list):
        raise InvalidInput("--sizes must be between 16 and 100000 objects each")
    run(
        get_settings(),
        sizes=size_list,
        queries=queries,
        clients=clients,
        duration_s=duration,
        json_path=json_path,
        keep=keep,
    )
