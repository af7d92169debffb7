"""``ssg maps list|delete``: the maps in the database, and deleting one with everything it holds."""

from __future__ import annotations

from typing import Annotated

import typer

app = typer.Typer(help="Maps in the database: list them, delete one.", no_args_is_help=True)


@app.command("list")
def list_maps() -> None:
    """Every map with its encoder, last frame and alive objects."""
    from service.runtime import Runtime

    with Runtime.open() as runtime, runtime.reader() as reader:
        for m in reader.list_maps():
            typer.echo(f"{m.map_id}\t{m.encoder}\tlast frame {m.last_frame}\t{m.n_objects} objects")


@app.command("delete")
def delete_map(
    map_id: Annotated[str, typer.Argument(help="The map to delete.")],
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")] = False,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Nodes deleted per transaction.")] = 2000,
    force: Annotated[
        bool,
        typer.Option("--force", help="Delete even while a writer's lease is live (a worker you stopped)."),
    ] = False,
) -> None:
    """Delete a map: its frames, segments, objects, predicates and history (refused while a worker writes it).

    The ingest spool of the map (frames not yet mapped, dead letter) is left alone.
    """
    from service.runtime import Runtime
    from service.spool import check_map_id

    check_map_id(map_id)
    if not yes:
        typer.confirm(f"delete map {map_id} with all its frames, objects and history?", abort=True)
    with Runtime.open() as runtime:
        deleted = runtime.store().delete_map(map_id, batch=batch, force=force)
    typer.echo(deleted.summary())
    if not deleted.existed:
        raise typer.Exit(1)
