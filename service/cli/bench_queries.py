"""``ssg bench queries``: text queries for hand-labelled real objects (top-k hits, objects, frames/s) per preset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from service.cli.source_options import FormatOption


def bench_queries(
    source: Annotated[str, typer.Option("--source", help="Frames, e.g. tum:../shared/data/redkitchen-b")],
    labels: Annotated[Path, typer.Option("--labels", help="Labels JSON (tests/data/redkitchen_labels.json)")],
    presets: Annotated[str, typer.Option("--presets", help="Presets, comma-separated")] = "offline,mobilesam",
    k: Annotated[int, typer.Option("--k", min=1, help="A label is found when a hit is in the top k")] = 3,
    threads: Annotated[int, typer.Option("--threads", min=0, help="torch CPU threads (0: all cores)")] = 1,
    up: Annotated[
        str | None, typer.Option("--up", help="World up 'x,y,z' for the support split (the kitchen: 0,-1,0)")
    ] = None,
    picture: Annotated[
        Path | None, typer.Option("--picture", help="Write the top-k crops (PNG) here")
    ] = None,
    sheet: Annotated[
        Path | None,
        typer.Option(
            "--sheet",
            help="Write every map object's crop here, most cells first, labelled with observations and cells "
            "(one PNG per preset: NAME_PRESET.png)",
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Config override KEY=VALUE, dotted (semantic.features=crop; mapping.stage2.min_near=0.9 for the mapper); repeatable",
        ),
    ] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")] = None,
    option: FormatOption = None,
) -> None:
    """Plain text queries for labelled objects: rank of the first hit, objects in the map, frames/s."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from service.bench.queries import main
    from service.errors import InvalidInput
    from service.sources import parse_options

    up_vec = None
    if up is not None:
        try:
            x, y, z = (float(v) for v in up.split(","))
        except ValueError:
            raise InvalidInput(f"--up must be three numbers 'x,y,z', got {up!r}") from None
        up_vec = (x, y, z)
    names = [p.strip() for p in presets.split(",") if p.strip()]
    main(
        source,
        labels,
        names,
        k=k,
        threads=threads,
        up=up_vec,
        json_path=json_path,
        picture=picture,
        assignments=set_,
        source_options=parse_options(option or []),
        sheet=sheet,
    )
