"""``ssg bench console``: the operator console's page load time and 3D frame rate in headless Chromium."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def bench_console(
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the figures to this JSON file.")
    ] = None,
    sizes: Annotated[str, typer.Option(help="Comma-separated map sizes (objects).")] = "1000,10000",
    loads: Annotated[
        int, typer.Option(min=1, max=20, help="Fresh page loads per size (median reported).")
    ] = 3,
    seconds: Annotated[
        float, typer.Option(min=2, max=120, help="Seconds of spinning per frame-rate measure.")
    ] = 6.0,
    fresh: Annotated[bool, typer.Option(help="Make the bench maps again instead of reusing them.")] = False,
) -> None:
    """Page load, a timeline step and the 3D view's frame rate at each map size (maps bench-console-N, kept)."""
    from service.bench.console import run
    from service.config import get_settings
    from service.errors import InvalidInput

    try:
        size_list = tuple(int(s) for s in sizes.split(",") if s.strip())
    except ValueError as exc:
        raise InvalidInput(f"--sizes must be integers separated by commas, got {sizes!r}") from exc
    if not size_list or any(n < 100 or n > 50_000 for n in size_list):
        raise InvalidInput("--sizes must be between 100 and 50000 objects each")
    run(get_settings(), sizes=size_list, loads=loads, seconds=seconds, json_path=json_path, fresh=fresh)
